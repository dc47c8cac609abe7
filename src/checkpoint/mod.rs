//! The authors' PyTorch checkpoints, read without Python: a zip archive holding `data.pkl` (the
//! pickled dict) and one raw entry per tensor storage. The reader parses untrusted bytes: the
//! pickle is interpreted by [`pickle`], which builds values and never runs anything, and every size
//! the file states is checked against the archive's actual entries before anything is allocated.

pub mod arch;
pub mod pickle;
pub mod zip;

use std::collections::BTreeMap;
use std::path::Path;

use pickle::{DType, TensorRef, Value};

/// Largest checkpoint file read (the published ones are 4 MB).
pub const MAX_FILE_BYTES: u64 = 512 << 20;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("zip archive at byte {offset}: {msg}; the file is damaged or not a torch checkpoint")]
    Archive { offset: usize, msg: String },
    #[error("data.pkl at byte {offset}: {msg}; the file is damaged or not a torch checkpoint")]
    Pickle { offset: usize, msg: String },
    #[error("data.pkl names {0}, which a checkpoint of weights has no use for; refused (nothing was run)")]
    Refused(String),
    #[error("{0}")]
    Content(String),
    #[error("the tensors do not match the CDS-MVSNet architecture: {0}")]
    Architecture(String),
}

/// One tensor's values.
#[derive(Debug, Clone, PartialEq)]
pub enum TensorData {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: TensorData,
}

impl Tensor {
    /// The values of a float32 tensor.
    pub fn f32(&self) -> Option<&[f32]> {
        match &self.data {
            TensorData::F32(v) => Some(v),
            TensorData::I64(_) => None,
        }
    }
}

/// A state_dict: tensor names (without DataParallel's `module.` prefix) to tensors.
pub type StateDict = BTreeMap<String, Tensor>;

fn content(msg: impl Into<String>) -> CheckpointError {
    CheckpointError::Content(msg.into())
}

fn dict_get<'a>(items: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    items.iter().find_map(|(k, v)| match k {
        Value::Str(s) if &**s == key => Some(v),
        _ => None,
    })
}

/// The state_dict inside a checkpoint's top-level value: `{"state_dict": ...}` (the authors'
/// layout), `{"model": ...}`, or a plain dict of tensors.
fn state_dict_value(top: &Value) -> Result<pickle::Items, CheckpointError> {
    let Value::Dict(items) = top else { return Err(content("the checkpoint's top level is not a dict")) };
    let inner = {
        let items = items.borrow();
        dict_get(&items, "state_dict").or_else(|| dict_get(&items, "model")).cloned()
    };
    match &inner {
        Some(Value::Dict(sd)) => Ok(sd.clone()),
        Some(_) => Err(content("the checkpoint's state_dict is not a dict")),
        None => Ok(items.clone()),
    }
}

fn numel(shape: &[u64]) -> Option<u64> {
    shape.iter().try_fold(1u64, |a, &d| a.checked_mul(d))
}

/// A tensor's values, after checking its view lies inside its storage and the storage's entry
/// holds exactly what the pickle says.
fn tensor(
    name: &str,
    t: &TensorRef,
    archive: &[u8],
    entries: &BTreeMap<&str, (usize, usize)>,
) -> Result<Tensor, CheckpointError> {
    let s = &t.storage;
    let (start, len) = *entries
        .get(s.key.as_str())
        .ok_or_else(|| content(format!("tensor {name}: its storage data/{} is not in the archive", s.key)))?;
    let esize = s.dtype.size() as u64;
    if s.numel.checked_mul(esize) != Some(len as u64) {
        return Err(content(format!(
            "tensor {name}: storage data/{} claims {} elements of {esize} bytes, the archive holds {len} bytes",
            s.key, s.numel
        )));
    }
    let n = numel(&t.shape).ok_or_else(|| content(format!("tensor {name}: size overflows")))?;
    // Row-major strides (torch.save of a state_dict writes contiguous tensors).
    let mut expect = 1u64;
    for (d, (&size, &stride)) in t.shape.iter().zip(&t.stride).enumerate().rev() {
        if size > 1 && stride != expect {
            return Err(content(format!(
                "tensor {name}: stride {stride} in dimension {d} is not contiguous"
            )));
        }
        expect = expect.saturating_mul(size);
    }
    let end = t.offset.checked_add(n).filter(|&e| e <= s.numel).ok_or_else(|| {
        content(format!(
            "tensor {name}: {n} elements at offset {} run past its storage of {} elements",
            t.offset, s.numel
        ))
    })?;
    let bytes = &archive[start + (t.offset * esize) as usize..start + (end * esize) as usize];
    let shape = t.shape.iter().map(|&d| d as usize).collect();
    let data = match s.dtype {
        DType::F32 => TensorData::F32(
            bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        ),
        DType::I64 => TensorData::I64(
            bytes
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect(),
        ),
        other => {
            return Err(content(format!(
                "tensor {name}: element type {other:?}; the network's weights are float32"
            )));
        }
    };
    Ok(Tensor { shape, data })
}

/// Reads the state_dict of a checkpoint held in `archive` (any state_dict: see [`arch::check`]
/// for the network's).
pub fn read_state_dict(archive: &[u8]) -> Result<StateDict, CheckpointError> {
    let entries = zip::entries(archive)?;
    let pkl = entries
        .iter()
        .find(|e| e.name.ends_with("/data.pkl") && e.name.matches('/').count() == 1)
        .ok_or_else(|| {
            content("the archive has no data.pkl: not a torch checkpoint (torch.save of a dict)")
        })?;
    let prefix = &pkl.name[..pkl.name.len() - "data.pkl".len()];
    let mut storages = BTreeMap::new();
    for e in &entries {
        if let Some(key) = e.name.strip_prefix(prefix).and_then(|r| r.strip_prefix("data/")) {
            storages.insert(key, (e.start, e.len));
        }
    }
    let top = pickle::load(&archive[pkl.start..pkl.start + pkl.len])?;
    let items = state_dict_value(&top)?;
    let mut out = StateDict::new();
    for (k, v) in items.borrow().iter() {
        let Value::Str(k) = k else { return Err(content("a state_dict key is not a string")) };
        let Value::Tensor(t) = v else {
            return Err(content(format!("state_dict entry {k} is not a tensor")));
        };
        let name = k.strip_prefix("module.").unwrap_or(k);
        let t = tensor(name, t, archive, &storages)?;
        if out.insert(name.to_string(), t).is_some() {
            return Err(content(format!("state_dict names {name} twice")));
        }
    }
    Ok(out)
}

/// Reads and checks the network's checkpoint at `path`: every tensor CDS-MVSNet needs, with its
/// shape (see [`arch`]).
pub fn read_network(path: &Path) -> crate::Result<StateDict> {
    let wrap = |e: CheckpointError| crate::Error::Model(format!("{}: {e}", path.display()));
    let meta = std::fs::metadata(path).map_err(|e| crate::Error::io(path, e))?;
    if meta.len() > MAX_FILE_BYTES {
        return Err(crate::Error::Model(format!(
            "{}: {} bytes, more than a checkpoint of this network can be ({MAX_FILE_BYTES})",
            path.display(),
            meta.len()
        )));
    }
    let bytes = std::fs::read(path).map_err(|e| crate::Error::io(path, e))?;
    let sd = read_state_dict(&bytes).map_err(wrap)?;
    arch::check(&sd).map_err(wrap)?;
    Ok(sd)
}
