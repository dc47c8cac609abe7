//! A published checkpoint converted without torch (`cdsmvs::reweight`) against the torch export
//! (`make official-models`, `python -m cdsmvs.export`): every initializer of every graph equal bit
//! for bit, so the two sets compute the same depth maps.

use std::path::{Path, PathBuf};

use cdsmvs::checkpoint::read_network;
use cdsmvs::io::models::ModelSet;
use cdsmvs::reweight::{onnx_patch, write_model_set, Source};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn shared_or_skip(rel: &str) -> Option<PathBuf> {
    let p = root().join("../shared").join(rel);
    if p.exists() {
        return Some(p);
    }
    assert!(std::env::var("CI").as_deref() != Ok("true"), "{} is missing under CI=true", p.display());
    eprintln!("skipped: {} is absent", p.display());
    None
}

fn source(name: &str, file: &str) -> Source {
    Source {
        name: name.into(),
        file: file.into(),
        sha256: "0".repeat(64),
        url: None,
        trained_on: "test".into(),
        terms: "test".into(),
    }
}

fn raw_initializers(path: &Path) -> Vec<(String, Vec<u8>)> {
    let b = std::fs::read(path).unwrap();
    onnx_patch::initializers(&b, &path.display().to_string())
        .unwrap()
        .into_iter()
        .map(|i| {
            let (s, e) = i.raw.unwrap();
            (i.name, b[s..e].to_vec())
        })
        .collect()
}

fn compare(name: &str, file: &str, torch_export: &Path) {
    let Some(ck) = shared_or_skip(&format!("weights/official/{name}/{file}")) else { return };
    if !torch_export.join("manifest.json").is_file() {
        assert!(
            name != "both_dtu_blended" || std::env::var("CI").as_deref() != Ok("true"),
            "{} is missing under CI=true: make official-models",
            torch_export.display()
        );
        eprintln!("skipped: no torch export in {}", torch_export.display());
        return;
    }
    let sd = read_network(&ck).unwrap();
    let out = tempfile::tempdir().unwrap();
    write_model_set(&sd, &root().join("models"), out.path(), &source(name, file)).unwrap();
    let ours = ModelSet::open(out.path()).unwrap();
    let theirs = ModelSet::open(torch_export).unwrap();
    assert_eq!(ours.manifest.graphs.len(), theirs.manifest.graphs.len());
    let mut total = 0usize;
    for (key, g) in &theirs.manifest.graphs {
        let a = raw_initializers(&out.path().join(&g.file));
        let b = raw_initializers(&torch_export.join(&g.file));
        assert_eq!(a.len(), b.len(), "{key}");
        for ((na, va), (nb, vb)) in a.iter().zip(&b) {
            assert_eq!(na, nb, "{key}");
            assert_eq!(va.len(), vb.len(), "{key}: {na}");
            // The exporter folds batch norms with IEEE float32 operations (export/fold.py), as
            // reweight::fold does: every value equal bit for bit, the first difference named.
            if let Some((i, (p, q))) = floats(va)
                .into_iter()
                .zip(floats(vb))
                .enumerate()
                .find(|(_, (p, q))| p.to_bits() != q.to_bits())
            {
                panic!("{name}: {key}: {na}[{i}] is {p:e}, the torch export has {q:e}");
            }
            total += va.len() / 4;
        }
    }
    eprintln!("{name}: all {total} initializer values equal the torch export's bit for bit");
}

fn floats(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

#[test]
fn both_dtu_blended_equals_the_torch_export() {
    compare("both_dtu_blended", "cds_mvsnet.ckpt", &root().join("build/official"));
}

#[test]
fn dtu_only_equals_the_torch_export() {
    compare("dtu_only", "checkpoint-epoch24.pth", &root().join("build/official_dtu_only"));
}

#[test]
fn fine_tuning_on_blended_equals_the_torch_export() {
    compare(
        "fine_tuning_on_blended",
        "cds_mvsnet.ckpt",
        &root().join("build/official_fine_tuning_on_blended"),
    );
}

#[test]
fn the_recipe_is_for_the_shipped_graphs() {
    // `python -m cdsmvs.export.recipe --template models` after every re-export of models/.
    let models = root().join("models");
    let recipe = cdsmvs::reweight::read_recipe(&models).unwrap();
    let set = ModelSet::open(&models).unwrap();
    assert_eq!(recipe.graphs.len(), set.manifest.graphs.len());
    for (key, g) in &set.manifest.graphs {
        assert_eq!(recipe.graphs[key].template_sha256, g.sha256, "{key}: recipe.json is for another export");
    }
    assert_eq!(recipe.temperature, set.manifest.temperature);
}
