//! The zip archive a PyTorch checkpoint is: entries stored without compression, read from bytes
//! already in memory. Every offset and size the archive states is checked against the bytes
//! there are before it is used, and every entry's CRC-32 is checked.

use super::CheckpointError;

/// Most entries an archive may list (a state_dict of a few hundred tensors needs a few hundred).
pub const MAX_ENTRIES: usize = 65_536;

/// One stored entry: its name and its bytes' range in the archive.
#[derive(Debug, Clone)]
pub struct Entry {
    pub name: String,
    pub start: usize,
    pub len: usize,
}

fn u16_at(b: &[u8], at: usize) -> Option<u16> {
    at.checked_add(2).and_then(|e| b.get(at..e)).map(|s| u16::from_le_bytes([s[0], s[1]]))
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    at.checked_add(4).and_then(|e| b.get(at..e)).map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    at.checked_add(8).and_then(|e| b.get(at..e)).map(|s| {
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        u64::from_le_bytes(a)
    })
}

fn corrupt(offset: usize, msg: impl Into<String>) -> CheckpointError {
    CheckpointError::Archive { offset, msg: msg.into() }
}

/// The CRC-32 of zip entries (IEEE 802.3).
pub fn crc32(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, slot) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
            *slot = c;
        }
        t
    });
    let mut c = !0u32;
    for &b in data {
        c = table[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// The end-of-central-directory record: where the central directory starts and how many entries.
fn central_directory(b: &[u8]) -> Result<(usize, usize), CheckpointError> {
    const EOCD: u32 = 0x0605_4b50;
    let lowest = b.len().saturating_sub(22 + 65_535);
    let at = (lowest..=b.len().saturating_sub(22))
        .rev()
        .find(|&i| u32_at(b, i) == Some(EOCD))
        .ok_or_else(|| corrupt(b.len(), "no end of central directory: not a zip archive (or truncated)"))?;
    let count = u16_at(b, at + 10).unwrap_or(0) as u64;
    let offset = u32_at(b, at + 16).unwrap_or(0) as u64;
    let (count, offset) = if (count == 0xffff || offset == 0xffff_ffff) && at >= 20 {
        // ZIP64: the locator just before the record points at the ZIP64 record.
        if u32_at(b, at - 20) != Some(0x0706_4b50) {
            return Err(corrupt(at, "ZIP64 sizes without a ZIP64 locator"));
        }
        let rec = u64_at(b, at - 12).unwrap_or(u64::MAX) as usize;
        if u32_at(b, rec) != Some(0x0606_4b50) {
            return Err(corrupt(rec, "ZIP64 locator does not point at a ZIP64 record"));
        }
        let count =
            u64_at(b, rec.saturating_add(32)).ok_or_else(|| corrupt(rec, "truncated ZIP64 record"))?;
        let offset =
            u64_at(b, rec.saturating_add(48)).ok_or_else(|| corrupt(rec, "truncated ZIP64 record"))?;
        (count, offset)
    } else {
        (count, offset)
    };
    if count as usize > MAX_ENTRIES {
        return Err(corrupt(at, format!("{count} entries (at most {MAX_ENTRIES})")));
    }
    if offset as usize > b.len() {
        return Err(corrupt(at, format!("central directory at {offset}, past the end ({})", b.len())));
    }
    Ok((offset as usize, count as usize))
}

/// The ZIP64 extra field's sizes and offset, for fields stored as 0xffffffff.
fn zip64_extra(extra: &[u8], mut fields: [&mut u64; 3]) {
    let mut i = 0;
    while i + 4 <= extra.len() {
        let id = u16_at(extra, i).unwrap_or(0);
        let len = u16_at(extra, i + 2).unwrap_or(0) as usize;
        let body = extra.get(i + 4..i + 4 + len).unwrap_or(&[]);
        if id == 1 {
            let mut at = 0;
            for f in fields.iter_mut() {
                if **f == 0xffff_ffff {
                    if let Some(v) = u64_at(body, at) {
                        **f = v;
                    }
                    at += 8;
                }
            }
            return;
        }
        i += 4 + len;
    }
}

/// The archive's entries, each checked: stored (not compressed), inside the archive, CRC-32 right.
pub fn entries(b: &[u8]) -> Result<Vec<Entry>, CheckpointError> {
    let (mut at, count) = central_directory(b)?;
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        if u32_at(b, at) != Some(0x0201_4b50) {
            return Err(corrupt(at, "expected a central directory entry"));
        }
        let trunc = || corrupt(at, "truncated central directory entry");
        let method = u16_at(b, at + 10).ok_or_else(trunc)?;
        let crc = u32_at(b, at + 16).ok_or_else(trunc)?;
        let mut csize = u32_at(b, at + 20).ok_or_else(trunc)? as u64;
        let mut usize_ = u32_at(b, at + 24).ok_or_else(trunc)? as u64;
        let nlen = u16_at(b, at + 28).ok_or_else(trunc)? as usize;
        let elen = u16_at(b, at + 30).ok_or_else(trunc)? as usize;
        let clen = u16_at(b, at + 32).ok_or_else(trunc)? as usize;
        let mut local = u32_at(b, at + 42).ok_or_else(trunc)? as u64;
        let name = b.get(at + 46..at + 46 + nlen).ok_or_else(trunc)?;
        let name = std::str::from_utf8(name).map_err(|_| corrupt(at, "entry name is not UTF-8"))?.to_string();
        let extra = b.get(at + 46 + nlen..at + 46 + nlen + elen).ok_or_else(trunc)?;
        zip64_extra(extra, [&mut usize_, &mut csize, &mut local]);
        if method != 0 {
            return Err(corrupt(
                at,
                format!("{name}: compressed (method {method}); torch stores entries uncompressed"),
            ));
        }
        if csize != usize_ {
            return Err(corrupt(at, format!("{name}: stored sizes differ ({csize} and {usize_})")));
        }
        let local = local as usize;
        if u32_at(b, local) != Some(0x0403_4b50) {
            return Err(corrupt(local, format!("{name}: no local header where the directory says")));
        }
        let ln = u16_at(b, local + 26).ok_or_else(trunc)? as usize;
        let le = u16_at(b, local + 28).ok_or_else(trunc)? as usize;
        let start = local + 30 + ln + le;
        let end = start.checked_add(csize as usize).filter(|&e| e <= b.len()).ok_or_else(|| {
            corrupt(local, format!("{name}: {csize} bytes at {start} run past the end ({})", b.len()))
        })?;
        if crc32(&b[start..end]) != crc {
            return Err(corrupt(start, format!("{name}: CRC-32 does not match (a damaged file)")));
        }
        out.push(Entry { name, start, len: end - start });
        at += 46 + nlen + elen + clen;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    #[test]
    fn crc_of_a_known_string() {
        assert_eq!(super::crc32(b"123456789"), 0xCBF4_3926);
    }
}
