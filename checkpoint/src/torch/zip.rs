//! The zip container of a `torch.save` file: its entries and where their bytes are, so that
//! storages are read in place from the memory map.
//!
//! `torch.save` (PyTorch's `PyTorchStreamWriter`, over miniz) writes every entry *stored*
//! (method 0, no compression), its data 64-byte aligned through the local header's extra field,
//! and zip64 records once an archive or an entry passes 4 GiB. That is all this reader accepts:
//! a compressed entry (a file re-zipped by another tool) is refused with its name.

use std::collections::HashMap;

/// One stored entry: its bytes are `archive[start..start + len]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Entry {
    pub start: usize,
    pub len: usize,
}

const EOCD: u32 = 0x0605_4b50;
const EOCD64_LOCATOR: u32 = 0x0706_4b50;
const EOCD64: u32 = 0x0606_4b50;
const CENTRAL: u32 = 0x0201_4b50;
const LOCAL: u32 = 0x0403_4b50;

/// Reading the zip container of a torch file failed. Each variant says where the archive is
/// cut or corrupt, by byte offset or entry name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ZipError {
    /// A field runs past the end of the bytes it is read from.
    #[error("truncated at byte {at}")]
    Truncated { at: usize },
    /// The file is shorter than the smallest zip archive (an end record of 22 bytes).
    #[error("too short for a zip archive: {len} bytes (truncated?)")]
    TooShort { len: usize },
    /// No end-of-central-directory record in the last 64 KiB of the file.
    #[error("no end-of-central-directory record: not a zip archive, or truncated")]
    NoEndRecord,
    /// The zip64 locator names an offset that holds no zip64 end record.
    #[error("the zip64 locator points at byte {at}, which holds no zip64 record")]
    NoZip64Record { at: usize },
    /// An offset or size of the archive (`what`) does not fit this machine's `usize`.
    #[error("{what} {value} does not fit this machine")]
    TooLarge { what: &'static str, value: u64 },
    /// The central directory, as the end record places it, runs past the end of the file.
    #[error("the central directory ({size} bytes at byte {offset}) runs past the end of the file ({len} bytes; truncated?)")]
    CentralDirectoryPastEnd { offset: u64, size: u64, len: usize },
    /// The end record claims more entries than the central directory has room for.
    #[error("the archive claims {count} entries in a {size}-byte central directory")]
    TooManyEntries { count: u64, size: u64 },
    /// Where the next central directory record should start, its signature is missing.
    #[error("no central directory record at byte {at}")]
    NoCentralRecord { at: usize },
    /// The central directory record at byte `at` runs past the end of the file.
    #[error("the central directory record at byte {at} runs past its end (truncated?)")]
    RecordPastEnd { at: usize },
    /// An entry is compressed; `torch.save` stores every entry as it is (method 0).
    #[error("entry {name:?} is compressed (method {method}); torch.save writes stored entries: re-save the file with torch.save")]
    Compressed { name: String, method: u16 },
    /// A stored entry whose compressed and uncompressed sizes differ.
    #[error("entry {name:?} is stored with {compressed} bytes for {size} (corrupt)")]
    SizeMismatch {
        name: String,
        compressed: u64,
        size: u64,
    },
    /// An entry's local header is not where its central record places it.
    #[error("entry {name:?}: no local header at byte {at} (corrupt)")]
    NoLocalHeader { name: String, at: usize },
    /// An entry's data runs past the end of the file.
    #[error(
        "entry {name:?} ({len} bytes at byte {start}) runs past the end of the file (truncated?)"
    )]
    EntryPastEnd {
        name: String,
        len: usize,
        start: usize,
    },
}

/// The `N` bytes of `b` at `at`.
fn bytes_at<const N: usize>(b: &[u8], at: usize) -> Result<[u8; N], ZipError> {
    at.checked_add(N)
        .and_then(|end| b.get(at..end))
        .and_then(|s| s.try_into().ok())
        .ok_or(ZipError::Truncated { at })
}

fn u16_at(b: &[u8], at: usize) -> Result<u16, ZipError> {
    bytes_at(b, at).map(u16::from_le_bytes)
}

fn u32_at(b: &[u8], at: usize) -> Result<u32, ZipError> {
    bytes_at(b, at).map(u32::from_le_bytes)
}

fn u64_at(b: &[u8], at: usize) -> Result<u64, ZipError> {
    bytes_at(b, at).map(u64::from_le_bytes)
}

fn to_usize(value: u64, what: &'static str) -> Result<usize, ZipError> {
    usize::try_from(value).map_err(|_| ZipError::TooLarge { what, value })
}

/// The entries of the zip archive `b`, by name. Errors say what is wrong and where.
pub fn entries(b: &[u8]) -> Result<HashMap<String, Entry>, ZipError> {
    // The end-of-central-directory record: 22 bytes plus a comment of at most 65 535.
    if b.len() < 22 {
        return Err(ZipError::TooShort { len: b.len() });
    }
    let lowest = b.len().saturating_sub(22 + 65_535);
    let eocd = (lowest..=b.len() - 22)
        .rev()
        .find(|&i| u32_at(b, i) == Ok(EOCD))
        .ok_or(ZipError::NoEndRecord)?;
    let mut count = u64::from(u16_at(b, eocd + 10)?);
    let mut cd_size = u64::from(u32_at(b, eocd + 12)?);
    let mut cd_offset = u64::from(u32_at(b, eocd + 16)?);
    if eocd >= 20 && u32_at(b, eocd - 20)? == EOCD64_LOCATOR {
        let at = to_usize(u64_at(b, eocd - 20 + 8)?, "zip64 record offset")?;
        if u32_at(b, at)? != EOCD64 {
            return Err(ZipError::NoZip64Record { at });
        }
        count = u64_at(b, at + 32)?;
        cd_size = u64_at(b, at + 40)?;
        cd_offset = u64_at(b, at + 48)?;
    }
    let cd_start = to_usize(cd_offset, "central directory offset")?;
    let cd_end = cd_start
        .checked_add(to_usize(cd_size, "central directory size")?)
        .filter(|&e| e <= b.len())
        .ok_or(ZipError::CentralDirectoryPastEnd {
            offset: cd_offset,
            size: cd_size,
            len: b.len(),
        })?;
    // Each central record is at least 46 bytes: a count beyond that is corrupt.
    if count > (cd_end - cd_start) as u64 / 46 {
        return Err(ZipError::TooManyEntries {
            count,
            size: cd_size,
        });
    }
    let mut out = HashMap::with_capacity(count as usize);
    let mut at = cd_start;
    for _ in 0..count {
        if u32_at(b, at)? != CENTRAL {
            return Err(ZipError::NoCentralRecord { at });
        }
        let method = u16_at(b, at + 10)?;
        let mut comp = u64::from(u32_at(b, at + 20)?);
        let mut size = u64::from(u32_at(b, at + 24)?);
        let name_len = usize::from(u16_at(b, at + 28)?);
        let extra_len = usize::from(u16_at(b, at + 30)?);
        let comment_len = usize::from(u16_at(b, at + 32)?);
        let mut local = u64::from(u32_at(b, at + 42)?);
        let name_at = at + 46;
        let name = b
            .get(name_at..name_at + name_len)
            .ok_or(ZipError::RecordPastEnd { at })?;
        let name = String::from_utf8_lossy(name).into_owned();
        // zip64 extended information (id 1): the 8-byte fields whose 4-byte ones are saturated.
        let extra = b
            .get(name_at + name_len..name_at + name_len + extra_len)
            .ok_or(ZipError::RecordPastEnd { at })?;
        let mut e = 0;
        while e + 4 <= extra.len() {
            let id = u16_at(extra, e)?;
            let len = usize::from(u16_at(extra, e + 2)?);
            if id == 1 {
                let mut f = e + 4;
                for v in [&mut size, &mut comp, &mut local] {
                    if *v == u64::from(u32::MAX) {
                        *v = u64_at(extra, f)?;
                        f += 8;
                    }
                }
            }
            e += 4 + len;
        }
        if method != 0 {
            return Err(ZipError::Compressed { name, method });
        }
        if comp != size {
            return Err(ZipError::SizeMismatch {
                name,
                compressed: comp,
                size,
            });
        }
        let local = to_usize(local, "local header offset")?;
        if u32_at(b, local)? != LOCAL {
            return Err(ZipError::NoLocalHeader { name, at: local });
        }
        let start =
            local + 30 + usize::from(u16_at(b, local + 26)?) + usize::from(u16_at(b, local + 28)?);
        let len = to_usize(size, "entry size")?;
        if start.checked_add(len).is_none_or(|end| end > b.len()) {
            return Err(ZipError::EntryPastEnd { name, len, start });
        }
        out.insert(name, Entry { start, len });
        at = name_at + name_len + extra_len + comment_len;
    }
    Ok(out)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A stored zip archive of `files`, laid out as `torch.save` lays one out (without its
    /// alignment padding).
    pub fn write(files: &[(&str, &[u8])]) -> Vec<u8> {
        let le16 = |v: &mut Vec<u8>, x: usize| v.extend_from_slice(&(x as u16).to_le_bytes());
        let le32 = |v: &mut Vec<u8>, x: usize| v.extend_from_slice(&(x as u32).to_le_bytes());
        let mut out = Vec::new();
        let mut central = Vec::new();
        for (name, data) in files {
            let offset = out.len();
            // version, flags, method (0: stored), time, date, crc (not checked), sizes, name.
            let common = |v: &mut Vec<u8>| {
                for _ in 0..5 {
                    le16(v, 0);
                }
                le32(v, 0);
                le32(v, data.len());
                le32(v, data.len());
                le16(v, name.len());
                le16(v, 0); // extra
            };
            le32(&mut out, LOCAL as usize);
            common(&mut out);
            out.extend_from_slice(name.as_bytes());
            out.extend_from_slice(data);
            le32(&mut central, CENTRAL as usize);
            le16(&mut central, 20); // version made by
            common(&mut central);
            le16(&mut central, 0); // comment
            le16(&mut central, 0); // disk
            le16(&mut central, 0); // internal attributes
            le32(&mut central, 0); // external attributes
            le32(&mut central, offset);
            central.extend_from_slice(name.as_bytes());
        }
        let cd_offset = out.len();
        out.extend_from_slice(&central);
        le32(&mut out, EOCD as usize);
        le32(&mut out, 0); // disk numbers
        le16(&mut out, files.len());
        le16(&mut out, files.len());
        le32(&mut out, central.len());
        le32(&mut out, cd_offset);
        le16(&mut out, 0); // comment
        out
    }

    #[test]
    fn reads_back_what_it_wrote_and_refuses_a_truncated_archive() {
        let z = write(&[("a/data.pkl", b"xyz"), ("a/data/0", &[1, 2, 3, 4])]);
        let e = entries(&z).unwrap();
        let d = e["a/data/0"];
        assert_eq!(&z[d.start..d.start + d.len], &[1, 2, 3, 4]);
        assert_eq!(&z[e["a/data.pkl"].start..][..3], b"xyz");
        for cut in [z.len() - 1, z.len() - 30, 40, 10] {
            assert!(entries(&z[..cut]).is_err(), "cut at {cut}");
        }
        assert_eq!(entries(&z[..10]), Err(ZipError::TooShort { len: 10 }));
        assert_eq!(entries(&z[..40]), Err(ZipError::NoEndRecord));
    }

    #[test]
    fn a_compressed_entry_is_refused_with_its_name_and_method() {
        let mut z = write(&[("a/data.pkl", b"xyz")]);
        let central = z
            .windows(4)
            .position(|w| w == CENTRAL.to_le_bytes())
            .unwrap();
        z[central + 10] = 8; // deflate
        let e = entries(&z).unwrap_err();
        assert_eq!(
            e,
            ZipError::Compressed {
                name: "a/data.pkl".into(),
                method: 8
            }
        );
        assert!(
            e.to_string().contains("\"a/data.pkl\" is compressed"),
            "{e}"
        );
    }
}
