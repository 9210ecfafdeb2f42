//! Checking an incoming frame before anything reads it: one bad frame is refused and counted,
//! never allowed to take the hub down.

use shm_types::abi::bytes_as_f32;
use shm_types::{FrameEncoding, FrameHeader, ABI_VERSION};

/// Why a frame was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("frame {seq}: ABI version {found}, the hub speaks {ABI_VERSION}; rebuild the producer from this checkout")]
    Abi { seq: u64, found: u32 },
    #[error("frame {seq}: encoding {found}, but this hub takes {expected} frames ({why})")]
    Encoding {
        seq: u64,
        found: String,
        expected: &'static str,
        why: &'static str,
    },
    #[error("frame {seq}: shape {found:?} differs from the configured {expected:?} ([frames] latent_size and hub.model.in_dim; with [hub.vae], [H, W, 3] = 16 x the latent grid)")]
    Shape {
        seq: u64,
        expected: Vec<u32>,
        found: Vec<u32>,
    },
    #[error("frame {seq}: the header says {header} payload bytes, the shape needs {expected}, the sample holds {found}")]
    PayloadLength {
        seq: u64,
        header: u64,
        expected: u64,
        found: usize,
    },
    #[error(
        "frame {seq}: {found} proprio values, the model takes {expected} (hub.model.proprio_dim)"
    )]
    Proprio {
        seq: u64,
        expected: usize,
        found: u32,
    },
    #[error("frame {seq}: {what}[{index}] is {value} (NaN or infinite); the frame is refused and its outputs flagged")]
    NonFinite {
        seq: u64,
        what: &'static str,
        index: usize,
        value: f32,
    },
}

/// What the hub expects of every frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameSpec {
    pub latent: [u32; 4],
    pub proprio_dim: usize,
    /// With the hub's VAE: frames are RGB8 `[H, W, 3]` of this size.
    pub image: Option<[u32; 2]>,
}

impl FrameSpec {
    /// Checks a frame's header against the spec and against the payload it came with.
    pub fn check(&self, h: &FrameHeader, payload_len: usize) -> Result<(), FrameError> {
        let seq = h.seq;
        if h.abi_version != ABI_VERSION {
            return Err(FrameError::Abi {
                seq,
                found: h.abi_version,
            });
        }
        // The expected shape on the stack: a frame that passes allocates nothing.
        let image_dims;
        let (encoding, dims, bytes_per_value, why): (_, &[u32], u64, _) = match self.image {
            None => (
                FrameEncoding::LatentF32,
                &self.latent[..],
                4,
                "no [hub.vae]: frames carry latents",
            ),
            Some([ih, iw]) => {
                image_dims = [ih, iw, 3];
                (
                    FrameEncoding::Rgb8,
                    &image_dims[..],
                    1,
                    "the hub encodes camera frames with its VAE ([hub.vae])",
                )
            }
        };
        if FrameEncoding::from_u32(h.encoding) != Some(encoding) {
            return Err(FrameError::Encoding {
                seq,
                found: FrameEncoding::from_u32(h.encoding)
                    .map_or_else(|| format!("#{}", h.encoding), |e| e.name().to_string()),
                expected: encoding.name(),
                why,
            });
        }
        if h.dims() != dims {
            return Err(FrameError::Shape {
                seq,
                expected: dims.to_vec(),
                found: h.dims().to_vec(),
            });
        }
        let expected = dims.iter().map(|&d| u64::from(d)).product::<u64>() * bytes_per_value;
        if h.payload_bytes != expected || payload_len as u64 != expected {
            return Err(FrameError::PayloadLength {
                seq,
                header: h.payload_bytes,
                expected,
                found: payload_len,
            });
        }
        if h.proprio_len as usize != self.proprio_dim {
            return Err(FrameError::Proprio {
                seq,
                expected: self.proprio_dim,
                found: h.proprio_len,
            });
        }
        Ok(())
    }

    /// The hub's check of a frame before its compute: the header against the spec and the
    /// payload, then every value (of an RGB8 frame, the proprio only: RGB8 has no non-finite
    /// values). A latent payload that is not a whole, aligned number of f32 values passes here:
    /// the engine refuses it with its own error.
    pub fn check_frame(&self, h: &FrameHeader, payload: &[u8]) -> Result<(), FrameError> {
        self.check(h, payload.len())?;
        if self.image.is_some() {
            return self.check_values(h, &[]);
        }
        match bytes_as_f32(payload) {
            Some(latent) => self.check_values(h, latent),
            None => Ok(()),
        }
    }

    /// Checks that every latent and proprio value is finite (after [`FrameSpec::check`]): no NaN
    /// may reach the model, and so none an action.
    pub fn check_values(&self, h: &FrameHeader, latent: &[f32]) -> Result<(), FrameError> {
        check_finite(h.seq, "latent", latent)?;
        check_finite(h.seq, "proprio", h.proprio())
    }
}

/// The frame check of every value: the first NaN or infinite value of `what` refuses frame `seq`
/// (the pipeline's check, and `hub-worker once`'s on its input tensors).
pub fn check_finite(seq: u64, what: &'static str, values: &[f32]) -> Result<(), FrameError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(FrameError::NonFinite {
            seq,
            what,
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good() -> (FrameSpec, FrameHeader) {
        let spec = FrameSpec {
            latent: [4, 1, 4, 4],
            proprio_dim: 3,
            image: None,
        };
        let h = FrameHeader {
            shape: [4, 1, 4, 4],
            ndim: 4,
            payload_bytes: 256,
            proprio_len: 3,
            ..FrameHeader::default()
        };
        (spec, h)
    }

    #[test]
    fn non_finite_values_are_named() {
        let (spec, mut h) = good();
        let mut latent = vec![0.5f32; 64];
        assert_eq!(spec.check_values(&h, &latent), Ok(()));
        latent[17] = f32::NAN;
        let e = spec.check_values(&h, &latent).unwrap_err();
        assert!(
            matches!(
                e,
                FrameError::NonFinite {
                    what: "latent",
                    index: 17,
                    ..
                }
            ),
            "{e}"
        );
        latent[17] = 0.0;
        h.proprio[2] = f32::INFINITY;
        let e = spec.check_values(&h, &latent).unwrap_err();
        assert!(e.to_string().contains("proprio[2] is inf"), "{e}");
    }

    #[test]
    fn rgb8_frames_are_checked_against_the_image_size() {
        let (mut spec, _) = good();
        spec.image = Some([64, 128]);
        let h = FrameHeader {
            encoding: 1,
            shape: [64, 128, 3, 0],
            ndim: 3,
            payload_bytes: 64 * 128 * 3,
            proprio_len: 3,
            ..FrameHeader::default()
        };
        assert_eq!(spec.check(&h, 64 * 128 * 3), Ok(()));
        let e = spec.check(&h, 64 * 128 * 3 - 1).unwrap_err();
        assert!(matches!(e, FrameError::PayloadLength { .. }), "{e}");
        let e = spec
            .check(
                &FrameHeader {
                    shape: [60, 128, 3, 0],
                    payload_bytes: 60 * 128 * 3,
                    ..h
                },
                60 * 128 * 3,
            )
            .unwrap_err();
        assert!(e.to_string().contains("[60, 128, 3]"), "{e}");
        let e = spec
            .check(&FrameHeader { encoding: 0, ..h }, 64 * 128 * 3)
            .unwrap_err();
        assert!(e.to_string().contains("takes rgb8"), "{e}");
    }

    /// The payload's values are read as the frame's encoding says: a latent's NaN refuses it, an
    /// RGB8 frame's bytes are never read as f32 (only its proprio), and a misaligned latent is
    /// left to the engine.
    #[test]
    fn a_frame_is_refused_by_its_values_as_its_encoding_reads_them() {
        /// The values as the hub reads them in place: f32-aligned bytes.
        fn as_bytes(v: &[f32]) -> &[u8] {
            // SAFETY: viewing initialized f32s as bytes is always valid.
            unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), size_of_val(v)) }
        }
        let (spec, h) = good();
        let mut latent = vec![0.5f32; 64];
        let check = |v: &[f32]| spec.check_frame(&h, as_bytes(v));
        assert_eq!(check(&latent), Ok(()));
        latent[5] = f32::NAN;
        let e = check(&latent).unwrap_err();
        assert!(
            matches!(
                e,
                FrameError::NonFinite {
                    what: "latent",
                    index: 5,
                    ..
                }
            ),
            "{e}"
        );
        // Misaligned by one byte: not read here.
        let mut shifted = vec![0u8; 257];
        shifted[1..].copy_from_slice(as_bytes(&latent));
        let start = usize::from(shifted.as_ptr().align_offset(4) != 1);
        assert_eq!(spec.check_frame(&h, &shifted[start..start + 256]), Ok(()));
        // A header defect is refused before any value is read.
        let short = spec.check_frame(&h, &as_bytes(&latent)[..252]).unwrap_err();
        assert!(matches!(short, FrameError::PayloadLength { .. }), "{short}");

        let rgb = FrameSpec {
            image: Some([4, 8]),
            ..spec
        };
        let mut frame = FrameHeader {
            encoding: FrameEncoding::Rgb8 as u32,
            shape: [4, 8, 3, 0],
            ndim: 3,
            payload_bytes: 96,
            ..h
        };
        // Pixels whose bytes, read as f32, would be NaN.
        let nan = vec![f32::NAN; 24];
        let pixels = as_bytes(&nan);
        assert_eq!(rgb.check_frame(&frame, pixels), Ok(()));
        frame.proprio[1] = f32::NAN;
        let e = rgb.check_frame(&frame, pixels).unwrap_err();
        assert!(
            matches!(
                e,
                FrameError::NonFinite {
                    what: "proprio",
                    index: 1,
                    ..
                }
            ),
            "{e}"
        );
    }

    #[test]
    fn a_good_frame_passes() {
        let (spec, h) = good();
        assert_eq!(spec.check(&h, 256), Ok(()));
    }

    #[test]
    fn each_defect_is_named() {
        let (spec, h) = good();
        let e = spec.check(&h, 255).unwrap_err();
        assert!(
            matches!(e, FrameError::PayloadLength { found: 255, .. }),
            "{e}"
        );
        let e = spec
            .check(
                &FrameHeader {
                    payload_bytes: 512,
                    ..h
                },
                256,
            )
            .unwrap_err();
        assert!(e.to_string().contains("says 512 payload bytes"), "{e}");
        let e = spec
            .check(
                &FrameHeader {
                    shape: [4, 1, 4, 8],
                    ..h
                },
                256,
            )
            .unwrap_err();
        assert!(e.to_string().contains("[4, 1, 4, 8]"), "{e}");
        let e = spec.check(&FrameHeader { ndim: 3, ..h }, 256).unwrap_err();
        assert!(matches!(e, FrameError::Shape { .. }), "{e}");
        let e = spec
            .check(&FrameHeader { encoding: 1, ..h }, 256)
            .unwrap_err();
        assert!(
            e.to_string().contains("rgb8") && e.to_string().contains("[hub.vae]"),
            "{e}"
        );
        let e = spec
            .check(&FrameHeader { encoding: 9, ..h }, 256)
            .unwrap_err();
        assert!(e.to_string().contains("#9"), "{e}");
        let e = spec
            .check(
                &FrameHeader {
                    proprio_len: 2,
                    ..h
                },
                256,
            )
            .unwrap_err();
        assert!(matches!(e, FrameError::Proprio { found: 2, .. }), "{e}");
        let e = spec
            .check(
                &FrameHeader {
                    abi_version: 99,
                    ..h
                },
                256,
            )
            .unwrap_err();
        assert!(matches!(e, FrameError::Abi { found: 99, .. }), "{e}");
    }
}
