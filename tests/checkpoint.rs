//! The checkpoint reader on our own seed checkpoint (`python -m cdsmvs.fuzz_seed`, saved the way
//! the authors save theirs) and on hostile variants of it, and on the published files.

use std::path::PathBuf;

mod common;

use cdsmvs::checkpoint::{arch, pickle, read_state_dict, zip, CheckpointError, TensorData};

fn seed() -> Vec<u8> {
    std::fs::read(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-corpus/checkpoint/seed.torch"))
        .unwrap()
}

#[test]
fn the_seed_reads_with_its_tensors_and_the_architecture_names_what_is_missing() {
    let sd = read_state_dict(&seed()).unwrap();
    assert_eq!(sd.len(), 40);
    let w = &sd["feature.conv00.conv.att_convs.2.weight"];
    assert_eq!(w.shape, [3, 3, 11, 11]);
    assert!(
        matches!(&sd["feature.conv00.conv.att_weights.1.num_batches_tracked"].data, TensorData::I64(v) if v == &[0])
    );
    let err = arch::check(&sd).unwrap_err().to_string();
    assert!(err.contains("347 missing (cost_regularization.0.conv0.bn.bias"), "{err}");
    let mut sd2 = sd.clone();
    sd2.insert("extra.weight".into(), w.clone());
    sd2.get_mut("refine_network.res.weight").unwrap().shape = vec![8, 1, 3, 3];
    let err = arch::check(&sd2).unwrap_err().to_string();
    assert!(err.contains("1 unexpected (extra.weight)"), "{err}");
    assert!(
        err.contains("refine_network.res.weight is [8, 1, 3, 3] F32, expected [1, 8, 3, 3] F32"),
        "{err}"
    );
}

#[test]
fn a_global_outside_the_allow_list_is_refused_by_name_and_never_run() {
    // cos\nsystem\n(S'touch /tmp/x'\ntR. in protocol 2 binary form: GLOBAL os.system, REDUCE.
    let evil = b"\x80\x02cos\nsystem\nq\x00X\x0b\x00\x00\x00touch /tmp/xq\x01\x85q\x02Rq\x03.";
    let err = pickle::load(evil).unwrap_err();
    assert!(matches!(&err, CheckpointError::Refused(g) if g == "os.system"), "{err}");
    assert!(err.to_string().contains("nothing was run"));
    let builtins = b"\x80\x02cbuiltins\neval\nq\x00.";
    assert!(matches!(pickle::load(builtins), Err(CheckpointError::Refused(_))));
}

#[test]
fn sizes_the_file_claims_are_checked_against_the_archive() {
    let b = seed();
    // A storage that claims more elements than its entry holds: the persistent id's numel.
    let entries = zip::entries(&b).unwrap();
    let pkl = entries.iter().find(|e| e.name.ends_with("data.pkl")).unwrap();
    let text = &b[pkl.start..pkl.start + pkl.len];
    // BININT1 81 ends the first storage tuple (3*3*3*3 elements): make it BININT 2^30.
    let at = text.windows(2).position(|w| w == [b'K', 81]).unwrap();
    let mut p = text[..at].to_vec();
    p.extend_from_slice(&[b'J', 0, 0, 0, 0x40]);
    p.extend_from_slice(&text[at + 2..]);
    let err = pickle_in_zip(&b, &p).unwrap_err().to_string();
    assert!(err.contains("claims 1073741824 elements"), "{err}");
    // Nested a million tuples deep: no stack overflow on drop.
    let mut deep = b"\x80\x02N".to_vec();
    deep.extend(std::iter::repeat_n(0x85u8, 1_000_000));
    deep.push(b'.');
    assert!(pickle::load(&deep).is_ok());
    // A truncated archive.
    assert!(matches!(read_state_dict(&b[..b.len() / 2]), Err(CheckpointError::Archive { .. })));
}

/// The seed's archive with `data.pkl` replaced (and its CRC fixed), read.
fn pickle_in_zip(seed: &[u8], pkl: &[u8]) -> Result<cdsmvs::checkpoint::StateDict, CheckpointError> {
    let mut entries = Vec::new();
    for e in zip::entries(seed).unwrap() {
        let data =
            if e.name.ends_with("data.pkl") { pkl.to_vec() } else { seed[e.start..e.start + e.len].to_vec() };
        entries.push((e.name, data));
    }
    read_state_dict(&common::stored_zip(&entries))
}

#[test]
fn the_published_checkpoints_read_whole() {
    let Some(root) = common::shared_file("weights/official") else { return };
    for (name, file) in [
        ("both_dtu_blended", "cds_mvsnet.ckpt"),
        ("dtu_only", "checkpoint-epoch24.pth"),
        ("fine_tuning_on_blended", "cds_mvsnet.ckpt"),
    ] {
        let sd = cdsmvs::checkpoint::read_network(&root.join(name).join(file)).unwrap();
        assert_eq!(sd.len(), 387, "{name}");
    }
}
