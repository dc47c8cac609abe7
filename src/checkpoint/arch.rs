//! The tensors CDS-MVSNet's state_dict holds, by name and shape, built from the network's layout
//! (spec sections 3-5): a checkpoint is checked against it before anything uses its values.

use std::collections::BTreeMap;

use super::{CheckpointError, StateDict, TensorData};

/// Whether an entry is float32 (weights) or int64 (batch norms' `num_batches_tracked`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    F32,
    I64,
}

/// Each dynamic convolution of the feature network: module path, input and output channels,
/// kernel sizes, whether its convolutions have a bias.
pub const DYNAMIC: [(&str, usize, usize, &[usize], bool); 9] = [
    ("feature.conv00.conv", 3, 8, &[3, 7, 11], false),
    ("feature.conv01.conv", 8, 8, &[3, 5, 7], false),
    ("feature.conv10.conv", 16, 16, &[3, 5], false),
    ("feature.conv11.conv", 16, 16, &[3, 5], false),
    ("feature.conv20.conv", 32, 32, &[1, 3], false),
    ("feature.conv21.conv", 32, 32, &[1, 3], false),
    ("feature.out1", 32, 32, &[1, 3], true),
    ("feature.out2", 16, 16, &[1, 3], true),
    ("feature.out3", 8, 8, &[1, 3], true),
];

/// Each stage's 3D U-Net layer (`conv{k}`): output channels and input channels of the weight
/// (`[out, in, 3, 3, 3]`; for the transposed ones, conv7, conv9 and conv11, the weight is
/// `[in, out, 3, 3, 3]` and its batch norm has `out` channels). `0` stands for the stage's C.
pub const COST_REG: [(usize, usize, usize, usize); 10] = [
    (0, 8, 0, 8),
    (1, 16, 8, 16),
    (2, 16, 16, 16),
    (3, 32, 16, 32),
    (4, 32, 32, 32),
    (5, 64, 32, 64),
    (6, 64, 64, 64),
    (7, 64, 32, 32),
    (9, 32, 16, 16),
    (11, 16, 8, 8),
];

pub const CHANNELS: [usize; 3] = [32, 16, 8];

fn bn(out: &mut BTreeMap<String, (Vec<usize>, Kind)>, prefix: &str, c: usize) {
    for p in ["weight", "bias", "running_mean", "running_var"] {
        out.insert(format!("{prefix}.{p}"), (vec![c], Kind::F32));
    }
    out.insert(format!("{prefix}.num_batches_tracked"), (vec![], Kind::I64));
}

/// Every tensor name of the network's state_dict with its shape and kind.
pub fn expected() -> BTreeMap<String, (Vec<usize>, Kind)> {
    let mut out = BTreeMap::new();
    let put = |out: &mut BTreeMap<_, _>, n: String, s: Vec<usize>| {
        out.insert(n, (s, Kind::F32));
    };
    for (p, cin, cout, ks, bias) in DYNAMIC {
        let k = ks.len();
        for (i, &s) in ks.iter().enumerate() {
            put(&mut out, format!("{p}.att_convs.{i}.weight"), vec![3, cin, s, s]);
            put(&mut out, format!("{p}.convs.{i}.weight"), vec![cout, cin, s, s]);
            if bias {
                put(&mut out, format!("{p}.convs.{i}.bias"), vec![cout]);
            }
        }
        put(&mut out, format!("{p}.att_weights.0.weight"), vec![4, k, 1, 1]);
        bn(&mut out, &format!("{p}.att_weights.1"), 4);
        put(&mut out, format!("{p}.att_weights.3.weight"), vec![k, 4, 1, 1]);
    }
    put(&mut out, "feature.downsample1.conv.weight".into(), vec![16, 8, 3, 3]);
    put(&mut out, "feature.downsample2.conv.weight".into(), vec![32, 16, 3, 3]);
    put(&mut out, "feature.inner1.conv.weight".into(), vec![16, 48, 1, 1]);
    put(&mut out, "feature.inner2.conv.weight".into(), vec![8, 24, 1, 1]);
    for (s, c) in CHANNELS.iter().enumerate() {
        let v = format!("stage_net.vis.{s}");
        for (i, cin) in [(0, 2), (1, 16), (2, 16)] {
            put(&mut out, format!("{v}.{i}.conv.weight"), vec![16, cin, 3, 3]);
            bn(&mut out, &format!("{v}.{i}.bn"), 16);
        }
        put(&mut out, format!("{v}.3.weight"), vec![1, 16, 1, 1]);
        put(&mut out, format!("{v}.3.bias"), vec![1]);
        let r = format!("cost_regularization.{s}");
        for (k, w0, w1, nb) in COST_REG {
            let w1 = if w1 == 0 { *c } else { w1 };
            put(&mut out, format!("{r}.conv{k}.conv.weight"), vec![w0, w1, 3, 3, 3]);
            bn(&mut out, &format!("{r}.conv{k}.bn"), nb);
        }
        put(&mut out, format!("{r}.prob.weight"), vec![1, 8, 3, 3, 3]);
    }
    let r = "refine_network";
    for (n, cin) in [("conv0", 3), ("conv1", 1), ("conv2", 8), ("conv3", 16)] {
        put(&mut out, format!("{r}.{n}.conv.weight"), vec![8, cin, 3, 3]);
        bn(&mut out, &format!("{r}.{n}.bn"), 8);
    }
    put(&mut out, format!("{r}.deconv.weight"), vec![8, 8, 3, 3]);
    bn(&mut out, &format!("{r}.bn"), 8);
    put(&mut out, format!("{r}.res.weight"), vec![1, 8, 3, 3]);
    out
}

fn list(names: &[String]) -> String {
    const SHOWN: usize = 8;
    let mut s = names.iter().take(SHOWN).cloned().collect::<Vec<_>>().join(", ");
    if names.len() > SHOWN {
        s.push_str(&format!(" and {} more", names.len() - SHOWN));
    }
    s
}

/// Checks `sd` holds exactly the network's tensors: names every missing and unexpected key and
/// every tensor of the wrong shape or kind.
pub fn check(sd: &StateDict) -> Result<(), CheckpointError> {
    let want = expected();
    let missing: Vec<String> = want.keys().filter(|k| !sd.contains_key(*k)).cloned().collect();
    let unexpected: Vec<String> = sd.keys().filter(|k| !want.contains_key(*k)).cloned().collect();
    let mut wrong = Vec::new();
    for (k, t) in sd {
        if let Some((shape, kind)) = want.get(k) {
            let got = match t.data {
                TensorData::F32(_) => Kind::F32,
                TensorData::I64(_) => Kind::I64,
            };
            if &t.shape != shape || got != *kind {
                wrong.push(format!("{k} is {:?} {got:?}, expected {shape:?} {kind:?}", t.shape));
            }
        }
    }
    let mut parts = Vec::new();
    if !missing.is_empty() {
        parts.push(format!("{} missing ({})", missing.len(), list(&missing)));
    }
    if !unexpected.is_empty() {
        parts.push(format!("{} unexpected ({})", unexpected.len(), list(&unexpected)));
    }
    if !wrong.is_empty() {
        parts.push(format!("{} of the wrong shape ({})", wrong.len(), list(&wrong)));
    }
    if parts.is_empty() {
        Ok(())
    } else {
        Err(CheckpointError::Architecture(format!(
            "{}; it is not a CDS-MVSNet checkpoint of the published architecture",
            parts.join("; ")
        )))
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_network_has_387_tensors_of_981622_parameters() {
        let e = super::expected();
        assert_eq!(e.len(), 387);
        let params: usize = e
            .values()
            .filter(|(_, k)| *k == super::Kind::F32)
            .filter(|(s, _)| !s.is_empty())
            .map(|(s, _)| s.iter().product::<usize>())
            .sum();
        // running statistics are buffers, not parameters
        let stats: usize = e
            .iter()
            .filter(|(n, _)| n.ends_with("running_mean") || n.ends_with("running_var"))
            .map(|(_, (s, _))| s.iter().product::<usize>())
            .sum();
        assert_eq!(params - stats, 981_622);
    }
}
