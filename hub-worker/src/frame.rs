//! Checking an incoming frame before anything reads it: one bad frame is refused and counted,
//! never allowed to take the hub down.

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
