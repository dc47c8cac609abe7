//! The folded tensors of the export's `kernel_weights` (python/cdsmvs/export/weights.py), computed
//! from a state_dict with the same float32 operations in the same order as the exporter does them,
//! so that each value is bit for bit the exporter's: `scale = gamma / sqrt(var + eps)`,
//! `weight * scale`, `beta - mean * scale`, `weight / T`. Every operation is IEEE float32 and
//! correctly rounded on both sides (the exporter takes its square root from numpy, not from
//! torch, whose vector `sqrt` is not correctly rounded: python/cdsmvs/export/fold.py), and Rust
//! never contracts `a - b * c` into a fused multiply-add.

use std::collections::BTreeMap;

use crate::checkpoint::arch::{CHANNELS, DYNAMIC};
use crate::checkpoint::StateDict;
use crate::error::{Error, Result};

/// Named tensors: shape and values.
pub type Pool = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

const BN_EPS: f32 = 1e-5;

fn get<'a>(sd: &'a StateDict, name: &str) -> Result<&'a [f32]> {
    sd.get(name)
        .and_then(|t| t.f32())
        .ok_or_else(|| Error::Model(format!("the checkpoint has no float32 tensor {name}")))
}

/// A batch norm's scale `gamma / sqrt(var + eps)` and shift `beta - mean * scale`.
fn bn(sd: &StateDict, prefix: &str) -> Result<(Vec<f32>, Vec<f32>)> {
    let g = get(sd, &format!("{prefix}.weight"))?;
    let b = get(sd, &format!("{prefix}.bias"))?;
    let m = get(sd, &format!("{prefix}.running_mean"))?;
    let v = get(sd, &format!("{prefix}.running_var"))?;
    let scale: Vec<f32> = g.iter().zip(v).map(|(&g, &v)| g / (v + BN_EPS).sqrt()).collect();
    let shift = b.iter().zip(m).zip(&scale).map(|((&b, &m), &s)| b - m * s).collect();
    Ok((scale, shift))
}

/// `w * scale` with `scale` running along dimension `axis` (0 or 1) of `shape`.
fn scaled(w: &[f32], shape: &[usize], scale: &[f32], axis: usize) -> Vec<f32> {
    let inner: usize = shape[axis + 1..].iter().product();
    let n = shape[axis];
    w.iter().enumerate().map(|(i, &x)| x * scale[(i / inner) % n]).collect()
}

fn shape_of(sd: &StateDict, name: &str) -> Vec<usize> {
    sd.get(name).map(|t| t.shape.clone()).unwrap_or_default()
}

/// The `kernel_weights` tensors of `sd` at `temperature`, named as the exporter names them.
pub fn kernel_weights(sd: &StateDict, temperature: f32) -> Result<Pool> {
    let mut out = Pool::new();
    for (path, _cin, cout, ks, bias) in DYNAMIC {
        let layer = path.rsplit('.').find(|p| *p != "conv").unwrap_or(path);
        for (k, _) in ks.iter().enumerate() {
            let att = format!("{path}.att_convs.{k}.weight");
            let conv = format!("{path}.convs.{k}.weight");
            let (sa, sc) = (shape_of(sd, &att), shape_of(sd, &conv));
            let mut w = get(sd, &att)?.to_vec();
            w.extend_from_slice(get(sd, &conv)?);
            let mut shape = sc.clone();
            shape[0] = sa[0] + sc[0];
            out.insert(format!("{layer}.merged{k}.weight"), (shape, w));
            let mut b = vec![0f32; 3 + cout];
            if bias {
                b[3..].copy_from_slice(get(sd, &format!("{path}.convs.{k}.bias"))?);
            }
            out.insert(format!("{layer}.merged{k}.bias"), (vec![3 + cout], b));
        }
        let kk = ks.len();
        let (scale, shift) = bn(sd, &format!("{path}.att_weights.1"))?;
        let first = get(sd, &format!("{path}.att_weights.0.weight"))?;
        out.insert(format!("{layer}.hidden.weight"), (vec![4, kk], scaled(first, &[4, kk], &scale, 0)));
        out.insert(format!("{layer}.hidden.bias"), (vec![4], shift));
        let last: Vec<f32> =
            get(sd, &format!("{path}.att_weights.3.weight"))?.iter().map(|&w| w / temperature).collect();
        let logits = if kk == 2 { (0..4).map(|j| last[j] - last[4 + j]).collect() } else { last };
        out.insert(format!("{layer}.logits.weight"), (vec![logits.len() / 4, 4], logits));
    }
    for (name, flat) in [("downsample1", false), ("downsample2", false), ("inner1", true), ("inner2", true)] {
        let key = format!("feature.{name}.conv.weight");
        let mut shape = shape_of(sd, &key);
        if flat {
            shape.truncate(2);
        }
        out.insert(format!("{name}.weight"), (shape, get(sd, &key)?.to_vec()));
    }
    for (s, _) in CHANNELS.iter().enumerate() {
        let r = format!("cost_regularization.{s}");
        let st = format!("stage{}", s + 1);
        for k in [0, 1, 2, 3, 4, 5, 6, 7, 9] {
            let (scale, shift) = bn(sd, &format!("{r}.conv{k}.bn"))?;
            let wn = format!("{r}.conv{k}.conv.weight");
            let shape = shape_of(sd, &wn);
            // ConvTranspose3d weights are [in, out, ...]: the scale runs along dimension 1.
            let axis = if k == 7 || k == 9 { 1 } else { 0 };
            out.insert(
                format!("{st}.conv{k}.weight"),
                (shape.clone(), scaled(get(sd, &wn)?, &shape, &scale, axis)),
            );
            out.insert(format!("{st}.conv{k}.bias"), (vec![shift.len()], shift));
        }
        let (scale, shift) = bn(sd, &format!("{r}.conv11.bn"))?;
        let mut head = get(sd, &format!("{r}.conv11.conv.weight"))?.to_vec();
        head.extend_from_slice(&scale);
        head.extend_from_slice(&shift);
        head.extend_from_slice(get(sd, &format!("{r}.prob.weight"))?);
        out.insert(format!("{st}.head"), (vec![head.len()], head));
        let v = format!("stage_net.vis.{s}");
        for k in 0..3 {
            let (scale, shift) = bn(sd, &format!("{v}.{k}.bn"))?;
            let wn = format!("{v}.{k}.conv.weight");
            let shape = shape_of(sd, &wn);
            out.insert(
                format!("{st}.vis{k}.weight"),
                (shape.clone(), scaled(get(sd, &wn)?, &shape, &scale, 0)),
            );
            out.insert(format!("{st}.vis{k}.bias"), (vec![16], shift));
        }
        out.insert(
            format!("{st}.vis3.weight"),
            (vec![1, 16, 1, 1], get(sd, &format!("{v}.3.weight"))?.to_vec()),
        );
        out.insert(format!("{st}.vis3.bias"), (vec![1], get(sd, &format!("{v}.3.bias"))?.to_vec()));
    }
    let r = "refine_network";
    for n in ["conv0", "conv1", "conv2", "conv3"] {
        let (scale, shift) = bn(sd, &format!("{r}.{n}.bn"))?;
        let wn = format!("{r}.{n}.conv.weight");
        let shape = shape_of(sd, &wn);
        out.insert(format!("refine.{n}.weight"), (shape.clone(), scaled(get(sd, &wn)?, &shape, &scale, 0)));
        out.insert(format!("refine.{n}.bias"), (vec![8], shift));
    }
    let (scale, shift) = bn(sd, &format!("{r}.bn"))?;
    let shape = shape_of(sd, &format!("{r}.deconv.weight"));
    out.insert(
        "refine.deconv.weight".into(),
        (shape.clone(), scaled(get(sd, &format!("{r}.deconv.weight"))?, &shape, &scale, 1)),
    );
    out.insert("refine.deconv.bias".into(), (vec![8], shift));
    out.insert("refine.res.weight".into(), (vec![1, 8, 3, 3], get(sd, &format!("{r}.res.weight"))?.to_vec()));
    Ok(out)
}
