//! Test-only readers for numpy `.npy` arrays and `.npz` archives (zip of `.npy` members, stored
//! or deflate-compressed, with or without the zip64 extra fields `np.savez_compressed` writes).
//! Only little-endian `u1` / `f4` / `f8` C-order arrays are supported: what the fixtures hold.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

/// The element data of one array.
#[derive(Debug, Clone, PartialEq)]
pub enum NpyData {
    U8(Vec<u8>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

/// One numpy array: shape and data (C order).
#[derive(Debug, Clone, PartialEq)]
pub struct Npy {
    pub shape: Vec<usize>,
    pub data: NpyData,
}

impl Npy {
    pub fn u8(&self) -> Result<&[u8], String> {
        match &self.data {
            NpyData::U8(v) => Ok(v),
            other => Err(format!("expected uint8, got {}", kind(other))),
        }
    }
    pub fn f32(&self) -> Result<&[f32], String> {
        match &self.data {
            NpyData::F32(v) => Ok(v),
            other => Err(format!("expected float32, got {}", kind(other))),
        }
    }
}

fn kind(d: &NpyData) -> &'static str {
    match d {
        NpyData::U8(_) => "uint8",
        NpyData::F32(_) => "float32",
        NpyData::F64(_) => "float64",
    }
}

/// Parses one `.npy` file (format versions 1.0, 2.0 and 3.0).
pub fn parse_npy(bytes: &[u8], origin: &str) -> Result<Npy, String> {
    let err = |m: &str| format!("{origin}: {m}");
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(err("not a .npy file"));
    }
    let major = bytes[6];
    let (hlen, start) = match major {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(err("truncated header"));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(err(&format!("unsupported .npy version {v}"))),
    };
    let header = bytes
        .get(start..start + hlen)
        .ok_or_else(|| err("truncated header"))?;
    let header = std::str::from_utf8(header).map_err(|_| err("header is not text"))?;
    let field = |name: &str| -> Result<&str, String> {
        let key = format!("'{name}':");
        let at = header
            .find(&key)
            .ok_or_else(|| err(&format!("header lacks {name}")))?;
        Ok(header[at + key.len()..].trim_start())
    };
    let descr = field("descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|s| s.split('\'').next())
        .ok_or_else(|| err("bad descr"))?;
    if field("fortran_order")?.starts_with("True") {
        return Err(err("Fortran-order arrays are not supported"));
    }
    let shape_txt = field("shape")?;
    let shape_txt = shape_txt
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| err("bad shape"))?;
    let shape: Vec<usize> = shape_txt
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| err(&format!("bad dimension {s:?}"))))
        .collect::<Result<_, _>>()?;
    let n: usize = shape.iter().product();
    let body = &bytes[start + hlen..];
    let need = |size: usize| -> Result<&[u8], String> {
        body.get(..n * size).ok_or_else(|| {
            err(&format!(
                "data truncated: {} bytes for {n} x {size}",
                body.len()
            ))
        })
    };
    let data = match descr {
        "|u1" | "<u1" => NpyData::U8(need(1)?.to_vec()),
        "<f4" => NpyData::F32(
            need(4)?
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        "<f8" => NpyData::F64(
            need(8)?
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect(),
        ),
        d => return Err(err(&format!("unsupported dtype {d}"))),
    };
    Ok(Npy { shape, data })
}

fn u16_at(b: &[u8], at: usize) -> Result<u16, String> {
    b.get(at..at + 2)
        .map(|s| u16::from_le_bytes([s[0], s[1]]))
        .ok_or_else(|| "zip structure truncated".to_string())
}
fn u32_at(b: &[u8], at: usize) -> Result<u32, String> {
    b.get(at..at + 4)
        .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
        .ok_or_else(|| "zip structure truncated".to_string())
}
fn u64_at(b: &[u8], at: usize) -> Result<u64, String> {
    b.get(at..at + 8)
        .map(|s| {
            let mut a = [0u8; 8];
            a.copy_from_slice(s);
            u64::from_le_bytes(a)
        })
        .ok_or_else(|| "zip structure truncated".to_string())
}

/// Reads every member of an `.npz` archive: key (member name without `.npy`) -> array.
pub fn read_npz(path: &Path) -> Result<BTreeMap<String, Npy>, String> {
    let origin = path.display().to_string();
    let b = std::fs::read(path).map_err(|e| format!("cannot read {origin}: {e}"))?;
    let err = |m: String| format!("{origin}: {m}");
    // End of central directory: the last "PK\x05\x06" (a comment may follow it).
    let eocd = (0..b.len().saturating_sub(21))
        .rev()
        .find(|&i| b[i..i + 4] == *b"PK\x05\x06")
        .ok_or_else(|| err("no zip end-of-central-directory record".into()))?;
    let count = usize::from(u16_at(&b, eocd + 10).map_err(&err)?);
    let mut at = u32_at(&b, eocd + 16).map_err(&err)? as usize;
    let mut out = BTreeMap::new();
    for _ in 0..count {
        if u32_at(&b, at).map_err(&err)? != 0x0201_4b50 {
            return Err(err(format!("bad central directory entry at {at}")));
        }
        let method = u16_at(&b, at + 10).map_err(&err)?;
        let mut csize = u64::from(u32_at(&b, at + 20).map_err(&err)?);
        let mut usize_ = u64::from(u32_at(&b, at + 24).map_err(&err)?);
        let name_len = usize::from(u16_at(&b, at + 28).map_err(&err)?);
        let extra_len = usize::from(u16_at(&b, at + 30).map_err(&err)?);
        let comment_len = usize::from(u16_at(&b, at + 32).map_err(&err)?);
        let mut local = u64::from(u32_at(&b, at + 42).map_err(&err)?);
        let name = b
            .get(at + 46..at + 46 + name_len)
            .ok_or_else(|| err("name truncated".into()))?;
        let name = String::from_utf8_lossy(name).into_owned();
        // zip64 extra field (id 1): the 0xFFFFFFFF fields, in order usize, csize, offset.
        let extra = b
            .get(at + 46 + name_len..at + 46 + name_len + extra_len)
            .ok_or_else(|| err("extra truncated".into()))?;
        let mut e = 0;
        while e + 4 <= extra.len() {
            let id = u16_at(extra, e).map_err(&err)?;
            let len = usize::from(u16_at(extra, e + 2).map_err(&err)?);
            if id == 1 {
                let mut p = e + 4;
                for v in [&mut usize_, &mut csize, &mut local] {
                    if *v == 0xFFFF_FFFF {
                        *v = u64_at(extra, p).map_err(&err)?;
                        p += 8;
                    }
                }
            }
            e += 4 + len;
        }
        at += 46 + name_len + extra_len + comment_len;

        let local = local as usize;
        if u32_at(&b, local).map_err(&err)? != 0x0403_4b50 {
            return Err(err(format!("bad local header for {name}")));
        }
        let lname = usize::from(u16_at(&b, local + 26).map_err(&err)?);
        let lextra = usize::from(u16_at(&b, local + 28).map_err(&err)?);
        let start = local + 30 + lname + lextra;
        let raw = b
            .get(start..start + csize as usize)
            .ok_or_else(|| err(format!("{name}: data truncated")))?;
        let data = match method {
            0 => raw.to_vec(),
            8 => {
                let mut v = Vec::with_capacity(usize_ as usize);
                flate2::read::DeflateDecoder::new(raw)
                    .read_to_end(&mut v)
                    .map_err(|e| err(format!("{name}: inflate: {e}")))?;
                v
            }
            m => return Err(err(format!("{name}: unsupported zip method {m}"))),
        };
        if data.len() as u64 != usize_ {
            return Err(err(format!(
                "{name}: {} bytes, expected {usize_}",
                data.len()
            )));
        }
        let key = name.strip_suffix(".npy").unwrap_or(&name).to_string();
        let arr = parse_npy(&data, &format!("{origin}[{key}]"))?;
        out.insert(key, arr);
    }
    Ok(out)
}

/// Gets one array of an archive, with an error naming the file and key.
pub fn get<'a>(npz: &'a BTreeMap<String, Npy>, file: &str, key: &str) -> Result<&'a Npy, String> {
    npz.get(key).ok_or_else(|| {
        format!(
            "{file} has no array {key:?} (has {:?})",
            npz.keys().collect::<Vec<_>>()
        )
    })
}
