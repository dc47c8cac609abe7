//! A model set from a checkpoint, without torch: the installed default set's graphs (the
//! template) with every initializer's values replaced by the checkpoint's, as
//! `models/recipe.json` says (`python -m cdsmvs.export.recipe` writes it). Each initializer is a
//! tensor of the state_dict (`sd:NAME`) or a folded tensor of the export's `kernel_weights`
//! (`kw:NAME`, [`fold::kernel_weights`]); the graphs are otherwise the template's byte for byte,
//! so the set is what `python -m cdsmvs.export` writes for the same checkpoint.

pub mod fold;
pub mod onnx_patch;

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::checkpoint::{StateDict, TensorData};
use crate::error::{Error, Result};

pub const RECIPE_FILE: &str = "recipe.json";

#[derive(Debug, Clone, Deserialize)]
pub struct RecipeGraph {
    pub file: String,
    pub template_sha256: String,
    /// `[initializer name, source]` in the graph's order.
    pub initializers: Vec<(String, String)>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Recipe {
    pub format: String,
    pub version: u32,
    pub temperature: f64,
    pub graphs: BTreeMap<String, RecipeGraph>,
}

pub use crate::io::models::ModelSource as Source;

pub(crate) fn sha256_hex(b: &[u8]) -> String {
    Sha256::digest(b).iter().map(|x| format!("{x:02x}")).collect()
}

fn model_err(msg: String) -> Error {
    Error::Model(msg)
}

/// Reads `template/recipe.json`.
pub fn read_recipe(template: &Path) -> Result<Recipe> {
    let path = template.join(RECIPE_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| {
        model_err(format!(
            "{}: {e}; the template model set needs the recipe `python -m cdsmvs.export.recipe` writes",
            path.display()
        ))
    })?;
    let r: Recipe = serde_json::from_str(&text)
        .map_err(|e| model_err(format!("{}: not a recipe: {e}", path.display())))?;
    if r.format != "cdsmvs-recipe" || r.version != 1 {
        return Err(model_err(format!(
            "{}: format {:?} version {}, expected \"cdsmvs-recipe\" 1",
            path.display(),
            r.format,
            r.version
        )));
    }
    Ok(r)
}

/// The tensors initializers may name: `sd:` the state_dict's float tensors, `kw:` the folded ones.
fn pool(sd: &StateDict, temperature: f32) -> Result<fold::Pool> {
    let mut pool: fold::Pool =
        fold::kernel_weights(sd, temperature)?.into_iter().map(|(k, v)| (format!("kw:{k}"), v)).collect();
    for (k, t) in sd {
        if let TensorData::F32(v) = &t.data {
            pool.insert(format!("sd:{k}"), (t.shape.clone(), v.clone()));
        }
    }
    Ok(pool)
}

/// Writes into the empty folder `out` the template's graphs re-weighted with `sd` and a manifest
/// naming `source`. The template is checked against the recipe (each graph's SHA-256, each
/// initializer's name and size) before anything is written.
pub fn write_model_set(sd: &StateDict, template: &Path, out: &Path, source: &Source) -> Result<()> {
    let recipe = read_recipe(template)?;
    let mpath = template.join("manifest.json");
    let text = std::fs::read_to_string(&mpath).map_err(|e| Error::io(&mpath, e))?;
    let mut manifest: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| model_err(format!("{}: {e}", mpath.display())))?;
    let temperature = manifest.get("temperature").and_then(|t| t.as_f64()).unwrap_or(f64::NAN);
    if temperature != recipe.temperature {
        return Err(model_err(format!(
            "{}: temperature {temperature} differs from the recipe's {}; regenerate the recipe",
            mpath.display(),
            recipe.temperature
        )));
    }
    let tensors = pool(sd, temperature as f32)?;
    let graphs = manifest
        .get_mut("graphs")
        .and_then(|g| g.as_object_mut())
        .ok_or_else(|| model_err(format!("{}: no graphs", mpath.display())))?;
    let mut written = Vec::new();
    for (key, g) in graphs.iter_mut() {
        let rg = recipe.graphs.get(key).ok_or_else(|| {
            model_err(format!(
                "{}: graph {key} is not in the recipe; regenerate it",
                template.join(RECIPE_FILE).display()
            ))
        })?;
        let src = template.join(&rg.file);
        let mut bytes = std::fs::read(&src).map_err(|e| Error::io(&src, e))?;
        let what = src.display().to_string();
        if sha256_hex(&bytes) != rg.template_sha256 {
            return Err(model_err(format!(
                "{what}: not the graph the recipe was made for (SHA-256 differs); regenerate the recipe \
                 with `python -m cdsmvs.export.recipe`"
            )));
        }
        let inits = onnx_patch::initializers(&bytes, &what)?;
        if inits.len() != rg.initializers.len() {
            return Err(model_err(format!(
                "{what}: {} initializers, the recipe lists {}",
                inits.len(),
                rg.initializers.len()
            )));
        }
        for (init, (name, from)) in inits.iter().zip(&rg.initializers) {
            if &init.name != name {
                return Err(model_err(format!(
                    "{what}: initializer {} where the recipe has {name}",
                    init.name
                )));
            }
            let (_, values) = tensors.get(from).ok_or_else(|| {
                model_err(format!("{what}: initializer {name} comes from {from}, which is not computed"))
            })?;
            onnx_patch::patch(&mut bytes, init, values, &what)?;
        }
        let dest = out.join(&rg.file);
        crate::io::atomic::write_bytes_atomic(&dest, &bytes)?;
        written.push(dest);
        g["sha256"] = serde_json::Value::String(sha256_hex(&bytes));
    }
    let obj =
        manifest.as_object_mut().ok_or_else(|| model_err(format!("{}: not an object", mpath.display())))?;
    obj.remove("training");
    obj.insert("checkpoint".into(), serde_json::Value::String(source.file.clone()));
    obj.insert("source".into(), serde_json::to_value(source).map_err(|e| model_err(e.to_string()))?);
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| model_err(e.to_string()))? + "\n";
    crate::io::atomic::write_bytes_atomic(&out.join("manifest.json"), text.as_bytes())?;
    Ok(())
}
