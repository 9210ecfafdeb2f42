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

fn u16_at(b: &[u8], at: usize) -> Result<u16, String> {
    b.get(at..at + 2)
        .map(|s| u16::from_le_bytes([s[0], s[1]]))
        .ok_or_else(|| format!("truncated at byte {at}"))
}

fn u32_at(b: &[u8], at: usize) -> Result<u32, String> {
    b.get(at..at + 4)
        .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
        .ok_or_else(|| format!("truncated at byte {at}"))
}

fn u64_at(b: &[u8], at: usize) -> Result<u64, String> {
    b.get(at..at + 8)
        .map(|s| u64::from_le_bytes(s.try_into().unwrap_or([0; 8])))
        .ok_or_else(|| format!("truncated at byte {at}"))
}

fn to_usize(v: u64, what: &str) -> Result<usize, String> {
    usize::try_from(v).map_err(|_| format!("{what} {v} does not fit this machine"))
}

/// The entries of the zip archive `b`, by name. Errors say what is wrong and where.
pub fn entries(b: &[u8]) -> Result<HashMap<String, Entry>, String> {
    // The end-of-central-directory record: 22 bytes plus a comment of at most 65 535.
    if b.len() < 22 {
        return Err("too short for a zip archive (truncated?)".into());
    }
    let lowest = b.len().saturating_sub(22 + 65_535);
    let eocd = (lowest..=b.len() - 22)
        .rev()
        .find(|&i| u32_at(b, i) == Ok(EOCD))
        .ok_or("no end-of-central-directory record: not a zip archive, or truncated")?;
    let mut count = u64::from(u16_at(b, eocd + 10)?);
    let mut cd_size = u64::from(u32_at(b, eocd + 12)?);
    let mut cd_offset = u64::from(u32_at(b, eocd + 16)?);
    if eocd >= 20 && u32_at(b, eocd - 20)? == EOCD64_LOCATOR {
        let at = to_usize(u64_at(b, eocd - 20 + 8)?, "zip64 record offset")?;
        if u32_at(b, at)? != EOCD64 {
            return Err(format!(
                "the zip64 locator points at byte {at}, which holds no zip64 record"
            ));
        }
        count = u64_at(b, at + 32)?;
        cd_size = u64_at(b, at + 40)?;
        cd_offset = u64_at(b, at + 48)?;
    }
    let cd_start = to_usize(cd_offset, "central directory offset")?;
    let cd_end = cd_start
        .checked_add(to_usize(cd_size, "central directory size")?)
        .filter(|&e| e <= b.len())
        .ok_or("the central directory runs past the end of the file (truncated?)")?;
    // Each central record is at least 46 bytes: a count beyond that is corrupt.
    if count > (cd_end - cd_start) as u64 / 46 {
        return Err(format!(
            "the archive claims {count} entries in a {cd_size}-byte central directory"
        ));
    }
    let mut out = HashMap::with_capacity(count as usize);
    let mut at = cd_start;
    for _ in 0..count {
        if u32_at(b, at)? != CENTRAL {
            return Err(format!("no central directory record at byte {at}"));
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
            .ok_or("a central directory record runs past its end (truncated?)")?;
        let name = String::from_utf8_lossy(name).into_owned();
        // zip64 extended information (id 1): the 8-byte fields whose 4-byte ones are saturated.
        let extra = b
            .get(name_at + name_len..name_at + name_len + extra_len)
            .ok_or("a central directory record runs past its end (truncated?)")?;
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
            return Err(format!(
                "entry {name:?} is compressed (method {method}); torch.save writes stored entries: re-save the file with torch.save"
            ));
        }
        if comp != size {
            return Err(format!(
                "entry {name:?} is stored with {comp} bytes for {size} (corrupt)"
            ));
        }
        let local = to_usize(local, "local header offset")?;
        if u32_at(b, local)? != LOCAL {
            return Err(format!(
                "entry {name:?}: no local header at byte {local} (corrupt)"
            ));
        }
        let start =
            local + 30 + usize::from(u16_at(b, local + 26)?) + usize::from(u16_at(b, local + 28)?);
        let len = to_usize(size, "entry size")?;
        if start.checked_add(len).is_none_or(|end| end > b.len()) {
            return Err(format!(
                "entry {name:?} ({len} bytes at byte {start}) runs past the end of the file (truncated?)"
            ));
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
    }
}
