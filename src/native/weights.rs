//! The native kernels' weights: the named tensors of the export's `kernel_weights` graph.

use std::collections::HashMap;

use crate::error::{Error, Result};

/// Named weight tensors: shape and values.
pub type TensorMap = HashMap<String, (Vec<usize>, Vec<f32>)>;

/// Tensor `name` of `kernel_weights`, or an error saying to re-export.
pub(crate) fn tensor<'a>(map: &'a TensorMap, name: &str) -> Result<&'a (Vec<usize>, Vec<f32>)> {
    map.get(name).ok_or_else(|| {
        Error::Model(format!(
            "kernel_weights has no tensor {name}; re-export the models with `python -m cdsmvs.export`"
        ))
    })
}
