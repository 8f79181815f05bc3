//! A minimal, read-only zip reader for the archives `torch.save` writes.
//!
//! Only what torch checkpoints need: the central directory (with zip64 records and extra
//! fields) and STORED entries, returned as borrowed slices of the input. No decompression,
//! no encryption, no multi-disk archives, no file system access.
//!
//! Every offset and length comes from the untrusted file, so each one is checked against the
//! buffer before use; sizes are carried as `u64` until that check has passed. Every entry's
//! CRC-32 is verified, so a flipped bit in a tensor is an error, not changed weights. The one
//! exception is a stored CRC of 0: torch writes 0 when it saves with checksums switched off
//! (`torch.utils.serialization.config.save.compute_crc32 = False`), and such an entry can only
//! be checked structurally.

use std::collections::HashMap;

use crate::core::error::{quoted_name, Error, Result};

const EOCD_SIG: u32 = 0x0605_4b50;
const ZIP64_LOCATOR_SIG: u32 = 0x0706_4b50;
const ZIP64_EOCD_SIG: u32 = 0x0606_4b50;
const CENTRAL_SIG: u32 = 0x0201_4b50;
const LOCAL_SIG: u32 = 0x0403_4b50;

const EOCD_LEN: usize = 22;
const ZIP64_LOCATOR_LEN: usize = 20;
const ZIP64_EOCD_MIN_LEN: usize = 56;
const CENTRAL_MIN_LEN: usize = 46;
const LOCAL_MIN_LEN: usize = 30;
/// The EOCD record ends the file, possibly followed by a comment of at most 65535 bytes.
const EOCD_SEARCH_SPAN: usize = EOCD_LEN + 0xFFFF;

/// One STORED entry of the archive.
#[derive(Debug, Clone)]
pub struct Entry<'a> {
    pub name: String,
    pub data: &'a [u8],
}

/// The entries of an archive, in central-directory order, with lookup by name.
#[derive(Debug)]
pub struct Archive<'a> {
    pub entries: Vec<Entry<'a>>,
    by_name: HashMap<String, usize>,
}

impl<'a> Archive<'a> {
    pub fn get(&self, name: &str) -> Option<&Entry<'a>> {
        self.by_name.get(name).map(|&i| &self.entries[i])
    }
}

/// True when the bytes start like a zip archive (a local file header, or the end record of an
/// empty archive).
pub fn looks_like_zip(bytes: &[u8]) -> bool {
    bytes.len() >= 4 && (le32(bytes, 0) == Some(LOCAL_SIG) || le32(bytes, 0) == Some(EOCD_SIG))
}

fn le16(b: &[u8], at: usize) -> Option<u16> {
    let s = b.get(at..at.checked_add(2)?)?;
    Some(u16::from_le_bytes([s[0], s[1]]))
}

fn le32(b: &[u8], at: usize) -> Option<u32> {
    let s = b.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

fn le64(b: &[u8], at: usize) -> Option<u64> {
    let s = b.get(at..at.checked_add(8)?)?;
    let mut a = [0u8; 8];
    a.copy_from_slice(s);
    Some(u64::from_le_bytes(a))
}

/// `start..start+len` as a checked range inside a buffer of `total` bytes.
fn span(start: u64, len: u64, total: usize) -> Option<std::ops::Range<usize>> {
    let end = start.checked_add(len)?;
    if end > total as u64 {
        return None;
    }
    Some(start as usize..end as usize)
}

struct Directory {
    entries: u64,
    size: u64,
    offset: u64,
}

fn find_eocd(bytes: &[u8]) -> Option<usize> {
    if bytes.len() < EOCD_LEN {
        return None;
    }
    let last = bytes.len() - EOCD_LEN;
    let first = bytes.len().saturating_sub(EOCD_SEARCH_SPAN);
    (first..=last).rev().find(|&pos| {
        le32(bytes, pos) == Some(EOCD_SIG)
            && le16(bytes, pos + 20).is_some_and(|comment| pos + EOCD_LEN + comment as usize <= bytes.len())
    })
}

fn read_directory(bytes: &[u8], source: &str) -> Result<Directory> {
    let err = |m: String| Error::format(source, m);
    let eocd = find_eocd(bytes).ok_or_else(|| {
        err(format!(
            "not a zip archive: no end-of-central-directory record in the last {} bytes (file has {} bytes)",
            EOCD_SEARCH_SPAN.min(bytes.len()),
            bytes.len()
        ))
    })?;
    // Fields cannot be missing: find_eocd guaranteed 22 bytes at `eocd`.
    let disk = le16(bytes, eocd + 4).unwrap_or(0);
    let cd_disk = le16(bytes, eocd + 6).unwrap_or(0);
    let entries16 = le16(bytes, eocd + 10).unwrap_or(0);
    let size32 = le32(bytes, eocd + 12).unwrap_or(0);
    let offset32 = le32(bytes, eocd + 16).unwrap_or(0);

    let has_locator = eocd >= ZIP64_LOCATOR_LEN && le32(bytes, eocd - ZIP64_LOCATOR_LEN) == Some(ZIP64_LOCATOR_SIG);
    if has_locator {
        let loc = eocd - ZIP64_LOCATOR_LEN;
        let rec = le64(bytes, loc + 8).unwrap_or(u64::MAX);
        let rec_at = span(rec, ZIP64_EOCD_MIN_LEN as u64, bytes.len())
            .filter(|r| r.end <= loc)
            .ok_or_else(|| {
                err(format!(
                    "zip64 locator at byte offset {loc} points to byte offset {rec}, outside the archive ({} bytes)",
                    bytes.len()
                ))
            })?
            .start;
        if le32(bytes, rec_at) != Some(ZIP64_EOCD_SIG) {
            return Err(err(format!(
                "zip64 end-of-central-directory record expected at byte offset {rec_at} (signature 0x06064b50), found other bytes"
            )));
        }
        let disk64 = le32(bytes, rec_at + 16).unwrap_or(0);
        let cd_disk64 = le32(bytes, rec_at + 20).unwrap_or(0);
        if disk64 != 0 || cd_disk64 != 0 {
            return Err(err("multi-disk zip archives are not supported".to_string()));
        }
        return Ok(Directory {
            entries: le64(bytes, rec_at + 32).unwrap_or(0),
            size: le64(bytes, rec_at + 40).unwrap_or(0),
            offset: le64(bytes, rec_at + 48).unwrap_or(0),
        });
    }
    if disk != 0 || cd_disk != 0 {
        return Err(err("multi-disk zip archives are not supported".to_string()));
    }
    if entries16 == 0xFFFF || size32 == 0xFFFF_FFFF || offset32 == 0xFFFF_FFFF {
        return Err(err(format!(
            "end-of-central-directory record at byte offset {eocd} needs zip64 values, but no zip64 locator precedes it"
        )));
    }
    Ok(Directory { entries: entries16 as u64, size: size32 as u64, offset: offset32 as u64 })
}

/// Reads the central directory and resolves every entry to its data. Any entry that is not
/// STORED, or whose data lies outside the buffer, is an error naming it.
pub fn read_archive<'a>(bytes: &'a [u8], source: &str) -> Result<Archive<'a>> {
    let err = |m: String| Error::format(source, m);
    let dir = read_directory(bytes, source)?;
    let cd = span(dir.offset, dir.size, bytes.len()).ok_or_else(|| {
        err(format!(
            "central directory ({} bytes at byte offset {}) lies outside the archive ({} bytes)",
            dir.size,
            dir.offset,
            bytes.len()
        ))
    })?;
    // Each entry takes at least 46 bytes, so this also bounds the allocation below.
    let max_entries = (cd.len() / CENTRAL_MIN_LEN) as u64;
    if dir.entries > max_entries {
        return Err(err(format!(
            "central directory claims {} entries but its {} bytes hold at most {max_entries}",
            dir.entries,
            cd.len()
        )));
    }
    let mut entries = Vec::with_capacity(dir.entries as usize);
    let mut by_name = HashMap::with_capacity(dir.entries as usize);
    let mut pos = cd.start;
    for index in 0..dir.entries {
        let entry = read_central_entry(bytes, pos, cd.end, index, source)?;
        pos = entry.next;
        let name = entry.name.clone();
        if by_name.insert(name.clone(), entries.len()).is_some() {
            return Err(err(format!("zip entry {} appears twice in the central directory", quoted_name(&name))));
        }
        entries.push(Entry { name, data: local_data(bytes, &entry, source)? });
    }
    Ok(Archive { entries, by_name })
}

struct CentralEntry {
    name: String,
    /// Where the name's raw bytes are, to compare with the local header's copy.
    raw_name: std::ops::Range<usize>,
    /// The stored CRC-32 of the data; 0 when torch saved with `compute_crc32 = False`.
    crc32: u32,
    method: u16,
    flags: u16,
    compressed: u64,
    uncompressed: u64,
    local_offset: u64,
    next: usize,
}

fn read_central_entry(bytes: &[u8], pos: usize, cd_end: usize, index: u64, source: &str) -> Result<CentralEntry> {
    let err = |m: String| Error::format(source, m);
    if pos.checked_add(CENTRAL_MIN_LEN).is_none_or(|e| e > cd_end) {
        return Err(err(format!(
            "central directory entry #{index} at byte offset {pos} is cut off by the end of the directory (byte offset {cd_end})"
        )));
    }
    if le32(bytes, pos) != Some(CENTRAL_SIG) {
        return Err(err(format!(
            "central directory entry #{index}: expected signature 0x02014b50 at byte offset {pos}"
        )));
    }
    let f16 = |o: usize| le16(bytes, pos + o).unwrap_or(0);
    let f32_ = |o: usize| le32(bytes, pos + o).unwrap_or(0);
    let flags = f16(8);
    let method = f16(10);
    let mut compressed = f32_(20) as u64;
    let mut uncompressed = f32_(24) as u64;
    let name_len = f16(28) as usize;
    let extra_len = f16(30) as usize;
    let comment_len = f16(32) as usize;
    let disk = f16(34);
    let mut local_offset = f32_(42) as u64;
    let name_at = pos + CENTRAL_MIN_LEN;
    let next = name_at + name_len + extra_len + comment_len;
    if next > cd_end {
        return Err(err(format!(
            "central directory entry #{index} at byte offset {pos}: name/extra/comment ({} bytes) run past the end of the directory",
            name_len + extra_len + comment_len
        )));
    }
    let name = String::from_utf8_lossy(&bytes[name_at..name_at + name_len]).into_owned();
    let shown = quoted_name(&name);
    let crc32 = f32_(16);
    let extra = &bytes[name_at + name_len..name_at + name_len + extra_len];

    // Zip64 extra field: 8-byte replacements, in this order, for exactly those 32-bit fields
    // that hold the 0xFFFFFFFF marker.
    let mut want_uncompressed = uncompressed == 0xFFFF_FFFF;
    let mut want_compressed = compressed == 0xFFFF_FFFF;
    let mut want_offset = local_offset == 0xFFFF_FFFF;
    if want_uncompressed || want_compressed || want_offset {
        let mut found = false;
        let mut at = 0usize;
        while at + 4 <= extra.len() {
            let id = le16(extra, at).unwrap_or(0);
            let len = le16(extra, at + 2).unwrap_or(0) as usize;
            let body = extra.get(at + 4..at + 4 + len).ok_or_else(|| {
                err(format!("zip entry {shown}: extra field 0x{id:04x} runs past the end of the extra data"))
            })?;
            if id == 0x0001 {
                found = true;
                let mut p = 0usize;
                let mut take = |want: &mut bool, slot: &mut u64, what: &str| -> Result<()> {
                    if *want {
                        *slot = le64(body, p).ok_or_else(|| {
                            err(format!("zip entry {shown}: zip64 extra field too short for the {what}"))
                        })?;
                        p += 8;
                        *want = false;
                    }
                    Ok(())
                };
                take(&mut want_uncompressed, &mut uncompressed, "uncompressed size")?;
                take(&mut want_compressed, &mut compressed, "compressed size")?;
                take(&mut want_offset, &mut local_offset, "local header offset")?;
                break;
            }
            at += 4 + len;
        }
        if !found {
            return Err(err(format!(
                "zip entry {shown}: 32-bit size or offset fields hold the zip64 marker but there is no zip64 extra field"
            )));
        }
    }
    if disk != 0 && disk != 0xFFFF {
        return Err(err(format!("zip entry {shown}: lies on disk {disk}; multi-disk archives are not supported")));
    }
    Ok(CentralEntry {
        name,
        raw_name: name_at..name_at + name_len,
        crc32,
        method,
        flags,
        compressed,
        uncompressed,
        local_offset,
        next,
    })
}

fn local_data<'a>(bytes: &'a [u8], e: &CentralEntry, source: &str) -> Result<&'a [u8]> {
    let err = |m: String| Error::format(source, m);
    let name = quoted_name(&e.name);
    if e.flags & 0x0001 != 0 {
        return Err(err(format!("zip entry {name} is encrypted, which torch never writes")));
    }
    if e.method != 0 {
        let what = match e.method {
            8 => "deflate".to_string(),
            12 => "bzip2".to_string(),
            14 => "lzma".to_string(),
            93 => "zstd".to_string(),
            m => format!("method {m}"),
        };
        return Err(err(format!(
            "zip entry {name} is compressed ({what}); only STORED entries are supported, as written by torch.save"
        )));
    }
    if e.compressed != e.uncompressed {
        return Err(err(format!(
            "zip entry {name} is STORED but its compressed size {} differs from its size {}",
            e.compressed, e.uncompressed
        )));
    }
    let header = span(e.local_offset, LOCAL_MIN_LEN as u64, bytes.len()).ok_or_else(|| {
        err(format!(
            "zip entry {name}: local header at byte offset {} lies outside the archive ({} bytes)",
            e.local_offset,
            bytes.len()
        ))
    })?;
    let at = header.start;
    if le32(bytes, at) != Some(LOCAL_SIG) {
        return Err(err(format!(
            "zip entry {name}: expected a local header (signature 0x04034b50) at byte offset {at}"
        )));
    }
    let name_len = le16(bytes, at + 26).unwrap_or(0) as u64;
    let extra_len = le16(bytes, at + 28).unwrap_or(0) as u64;
    let local_name = span(at as u64 + LOCAL_MIN_LEN as u64, name_len, bytes.len());
    if local_name.is_none_or(|r| bytes[r] != bytes[e.raw_name.clone()]) {
        return Err(err(format!("zip entry {name}: the local header at byte offset {at} names a different entry")));
    }
    let data_start = at as u64 + LOCAL_MIN_LEN as u64 + name_len + extra_len;
    let data = span(data_start, e.compressed, bytes.len()).ok_or_else(|| {
        err(format!(
            "zip entry {name}: {} bytes of data at byte offset {data_start} run past the end of the archive ({} bytes)",
            e.compressed,
            bytes.len()
        ))
    })?;
    let data = &bytes[data];
    // torch writes 0 when it saves without checksums; any other value must match. Fuzz builds
    // (`--cfg fuzzing`) skip the comparison, as image decoders' fuzz builds skip theirs: almost
    // every mutated input would stop here, and the pickle and tensor readers behind it would go
    // unexplored.
    if e.crc32 != 0 && !cfg!(fuzzing) {
        let computed = crc32(data);
        if computed != e.crc32 {
            return Err(err(format!(
                "zip entry {name}: CRC-32 mismatch (stored 0x{:08x}, computed 0x{computed:08x}): the file is corrupt",
                e.crc32
            )));
        }
    }
    Ok(data)
}

/// CRC-32 (IEEE 802.3, reflected polynomial 0xEDB88320), as zip stores it; slicing by 8 bytes, so
/// that an 8 MB checkpoint costs milliseconds.
fn crc32(data: &[u8]) -> u32 {
    static TABLES: std::sync::OnceLock<[[u32; 256]; 8]> = std::sync::OnceLock::new();
    let t = TABLES.get_or_init(|| {
        let mut t = [[0u32; 256]; 8];
        for (i, slot) in t[0].iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
            *slot = c;
        }
        for k in 1..8 {
            let (done, rest) = t.split_at_mut(k);
            for (next, &prev) in rest[0].iter_mut().zip(done[k - 1].iter()) {
                *next = (prev >> 8) ^ done[0][(prev & 0xFF) as usize];
            }
        }
        t
    });
    let mut c = !0u32;
    let mut chunks = data.chunks_exact(8);
    for b in chunks.by_ref() {
        let lo = c ^ u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        c = t[7][(lo & 0xFF) as usize]
            ^ t[6][((lo >> 8) & 0xFF) as usize]
            ^ t[5][((lo >> 16) & 0xFF) as usize]
            ^ t[4][(lo >> 24) as usize]
            ^ t[3][b[4] as usize]
            ^ t[2][b[5] as usize]
            ^ t[1][b[6] as usize]
            ^ t[0][b[7] as usize];
    }
    for &b in chunks.remainder() {
        c = t[0][((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8);
    }
    !c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_is_zips() {
        // The standard check value of CRC-32/ISO-HDLC, and lengths around the 8-byte blocks.
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
        let data: Vec<u8> = (0..1000u32).map(|i| (i * 7 + 3) as u8).collect();
        let bytewise = |d: &[u8]| {
            let mut c = !0u32;
            for &b in d {
                c ^= b as u32;
                for _ in 0..8 {
                    c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
                }
            }
            !c
        };
        for n in [1, 7, 8, 9, 15, 16, 17, 999, 1000] {
            assert_eq!(crc32(&data[..n]), bytewise(&data[..n]), "{n} bytes");
        }
    }
}
