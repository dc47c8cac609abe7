//! Replacing the values of an ONNX graph's initializers in place, at the protobuf level: only the
//! bytes of each `raw_data` change, so the graph, its node order and every other field stay the
//! template's, byte for byte.

use crate::error::{Error, Result};

/// One initializer of the graph: its name, dimensions, ONNX data type and where its `raw_data`
/// lies in the file.
#[derive(Debug, Clone)]
pub struct Initializer {
    pub name: String,
    pub dims: Vec<i64>,
    pub data_type: i32,
    pub raw: Option<(usize, usize)>,
}

/// ONNX's FLOAT.
pub const FLOAT: i32 = 1;

fn varint(b: &[u8], at: &mut usize) -> Option<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let c = *b.get(*at)?;
        *at += 1;
        v |= ((c & 0x7f) as u64) << shift;
        if c & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

/// One protobuf field: number, wire type, its value's start and end in the buffer, and a varint's
/// value.
type Field = (u64, u8, usize, usize, u64);

/// The fields of one message in `b[start..end]`.
fn fields(b: &[u8], start: usize, end: usize) -> Option<Vec<Field>> {
    let mut out = Vec::new();
    let mut at = start;
    while at < end {
        let key = varint(b, &mut at)?;
        let (field, wt) = (key >> 3, (key & 7) as u8);
        match wt {
            0 => {
                let v = varint(b, &mut at)?;
                out.push((field, wt, at, at, v));
            }
            1 => {
                at = at.checked_add(8)?;
                out.push((field, wt, at - 8, at, 0));
            }
            2 => {
                let n = varint(b, &mut at)? as usize;
                let e = at.checked_add(n).filter(|&e| e <= end)?;
                out.push((field, wt, at, e, 0));
                at = e;
            }
            5 => {
                at = at.checked_add(4)?;
                out.push((field, wt, at - 4, at, 0));
            }
            _ => return None,
        }
    }
    (at == end).then_some(out)
}

/// The initializers of the ONNX model `b`, in the graph's order.
pub fn initializers(b: &[u8], what: &str) -> Result<Vec<Initializer>> {
    let bad = || Error::Model(format!("{what}: not a readable ONNX model"));
    let top = fields(b, 0, b.len()).ok_or_else(bad)?;
    let (gs, ge) = top.iter().find(|f| f.0 == 7 && f.1 == 2).map(|f| (f.2, f.3)).ok_or_else(bad)?;
    let mut out = Vec::new();
    for f in fields(b, gs, ge).ok_or_else(bad)? {
        if f.0 != 5 || f.1 != 2 {
            continue;
        }
        let mut init = Initializer { name: String::new(), dims: Vec::new(), data_type: 0, raw: None };
        for t in fields(b, f.2, f.3).ok_or_else(bad)? {
            match (t.0, t.1) {
                (1, 0) => init.dims.push(t.4 as i64),
                (1, 2) => {
                    let mut at = t.2;
                    while at < t.3 {
                        init.dims.push(varint(b, &mut at).ok_or_else(bad)? as i64);
                    }
                }
                (2, 0) => init.data_type = t.4 as i32,
                (8, 2) => init.name = String::from_utf8_lossy(&b[t.2..t.3]).into_owned(),
                (9, 2) => init.raw = Some((t.2, t.3)),
                (4, _) => {
                    return Err(Error::Model(format!(
                        "{what}: initializer {} keeps its values in float_data; re-export the template",
                        init.name
                    )))
                }
                _ => {}
            }
        }
        out.push(init);
    }
    Ok(out)
}

/// Writes `values` over initializer `init`'s raw data in `b`, after checking it is a float
/// tensor of as many elements.
pub fn patch(b: &mut [u8], init: &Initializer, values: &[f32], what: &str) -> Result<()> {
    let (s, e) =
        init.raw.ok_or_else(|| Error::Model(format!("{what}: initializer {} has no raw data", init.name)))?;
    if init.data_type != FLOAT || e - s != values.len() * 4 {
        return Err(Error::Model(format!(
            "{what}: initializer {} holds {} bytes of type {}, the checkpoint gives {} float32 values",
            init.name,
            e - s,
            init.data_type,
            values.len()
        )));
    }
    for (dst, v) in b[s..e].chunks_exact_mut(4).zip(values) {
        dst.copy_from_slice(&v.to_le_bytes());
    }
    Ok(())
}
