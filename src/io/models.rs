//! The exported graphs and their manifest (`manifest.json`, written by `python -m cdsmvs.export`).

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};

/// Graph keys the engine needs (`python -m cdsmvs.export` writes them since manifest version 3):
/// the feature network split after its first layer's convolutions (`feature_stem`, which depends
/// on the image alone, so the reference's is shared by all its pairs, and `feature_tail`), each
/// stage's visibility network alone (the engine computes the similarity entropy while warping),
/// each stage's 3D U-Net in two parts: its first layer on slabs of the cost volume
/// (`stageN_conv0`) and the rest up to its last transposed convolution (`stageN_cost_rest`; the
/// engine computes the end, see `CostRestGraph`), the refinement's residual alone (`refine_res`,
/// run on bands of rows), and the weights of the native kernels as the outputs of a graph
/// without inputs (`kernel_weights`). The ONNX backend runs all but the last, the native backend
/// only reads the last.
pub const REQUIRED_GRAPHS: [&str; 13] = [
    "feature_stem",
    "feature_tail",
    "stage1_vis",
    "stage1_conv0",
    "stage1_cost_rest",
    "stage2_vis",
    "stage2_conv0",
    "stage2_cost_rest",
    "stage3_vis",
    "stage3_conv0",
    "stage3_cost_rest",
    "refine_res",
    "kernel_weights",
];

#[derive(Debug, Clone, Deserialize)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<serde_json::Value>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct GraphSpec {
    pub file: String,
    pub sha256: String,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
}

/// The manifest of an export folder.
#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub checkpoint: String,
    pub temperature: f64,
    pub channels: Vec<usize>,
    pub ndepths: Vec<usize>,
    pub interval_ratios: Vec<f64>,
    pub graphs: BTreeMap<String, GraphSpec>,
    /// Training record of our own models (data, steps, validation metrics), when present.
    #[serde(default)]
    pub training: Option<serde_json::Value>,
    /// Where the weights of a converted set came from (`cdsmvs-run models get`), when present.
    #[serde(default)]
    pub source: Option<ModelSource>,
}

/// What the manifest of a set converted from a checkpoint says about its weights.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModelSource {
    /// The published name (`both_dtu_blended`, ...).
    pub name: String,
    /// The checkpoint's file name.
    pub file: String,
    pub sha256: String,
    /// Where it was fetched from.
    #[serde(default)]
    pub url: Option<String>,
    pub trained_on: String,
    pub terms: String,
}

/// A checked export folder: every graph present with the recorded checksum.
#[derive(Debug, Clone)]
pub struct ModelSet {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

impl ModelSet {
    /// Read `dir/manifest.json` and verify every graph the engine needs.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let mpath = dir.join("manifest.json");
        let text = std::fs::read_to_string(&mpath).map_err(|e| {
            Error::Model(format!(
                "{}: {e}; --models must name a folder written by `python -m cdsmvs.export`",
                mpath.display()
            ))
        })?;
        let manifest: Manifest = serde_json::from_str(&text)
            .map_err(|e| Error::Model(format!("{}: not a cdsmvs manifest: {e}", mpath.display())))?;
        if manifest.format != "cdsmvs-onnx" {
            return Err(Error::Model(format!(
                "{}: format is {:?}, expected \"cdsmvs-onnx\"",
                mpath.display(),
                manifest.format
            )));
        }
        if manifest.channels != [32, 16, 8] {
            return Err(Error::Model(format!(
                "{}: channels {:?} are not CDS-MVSNet's [32, 16, 8]",
                mpath.display(),
                manifest.channels
            )));
        }
        let set = Self { dir, manifest };
        for key in REQUIRED_GRAPHS.iter() {
            set.verify_graph(key)?;
        }
        Ok(set)
    }

    /// Check that graph `key` is listed, present and has the recorded checksum ([`ModelSet::open`]
    /// does this for [`REQUIRED_GRAPHS`]; optional graphs are checked by whoever opens them).
    pub fn verify_graph(&self, key: &str) -> Result<()> {
        let mpath = self.dir.join("manifest.json");
        let g = self.manifest.graphs.get(key).ok_or_else(|| {
            Error::Model(format!("{}: graph {key:?} is missing; re-export the models", mpath.display()))
        })?;
        let path = self.dir.join(&g.file);
        if !path.is_file() {
            return Err(Error::Model(format!(
                "{}: graph file listed in {} is missing; re-export the models",
                path.display(),
                mpath.display()
            )));
        }
        let sum = sha256_file(&path)?;
        if sum != g.sha256 {
            return Err(Error::Model(format!(
                "{}: checksum {sum} does not match the manifest ({}); the file was changed or \
                 belongs to another export — re-export the models",
                path.display(),
                g.sha256
            )));
        }
        Ok(())
    }

    /// Where the weights came from, for a set converted from a checkpoint.
    pub fn source(&self) -> Option<&ModelSource> {
        self.manifest.source.as_ref()
    }

    /// Whether the export has graph `key` (checked by [`ModelSet::open`] when it is one the
    /// engine knows).
    pub fn has_graph(&self, key: &str) -> bool {
        self.manifest.graphs.contains_key(key)
    }

    /// Path of one graph.
    pub fn graph_path(&self, key: &str) -> Result<PathBuf> {
        self.manifest
            .graphs
            .get(key)
            .map(|g| self.dir.join(&g.file))
            .ok_or_else(|| Error::Model(format!("{}: no graph {key:?}", self.dir.display())))
    }
}

/// Where a program is installed, for [`default_models_search`]: the caller says (the library
/// reads neither the environment nor the process's own path).
#[derive(Debug, Clone, Copy, Default)]
pub struct ModelsSearch<'a> {
    /// Model folders installed with a package, tried first (the Python module passes the
    /// `share/cdsmvs/models` its wheel installed).
    pub installed: &'a [PathBuf],
    /// The running executable (the binary passes `std::env::current_exe()`).
    pub exe: Option<&'a Path>,
    /// The working directory.
    pub cwd: Option<&'a Path>,
    /// The folder of fetched sets (`cdsmvs-run models get`; see [`fetched_models_root`]), where
    /// `--models NAME` looks for `NAME`.
    pub fetched: Option<&'a Path>,
}

/// The folder `cdsmvs-run models get` puts sets in: `$XDG_DATA_HOME/cdsmvs/models` when that is
/// an absolute path, else `$HOME/.local/share/cdsmvs/models` (the XDG base directory rules). The
/// caller passes the two variables; `None` when neither gives a folder.
pub fn fetched_models_root(xdg_data_home: Option<&Path>, home: Option<&Path>) -> Option<PathBuf> {
    let base = match xdg_data_home.filter(|p| p.is_absolute()) {
        Some(x) => x.to_path_buf(),
        None => home.filter(|h| h.is_absolute())?.join(".local").join("share"),
    };
    Some(base.join("cdsmvs").join("models"))
}

/// Whether `s` is a set's name rather than a path: no separator, not `.` or `..`.
fn is_plain_name(s: &Path) -> bool {
    let t = s.to_string_lossy();
    !t.is_empty() && !t.contains('/') && !t.contains(std::path::MAIN_SEPARATOR) && t != "." && t != ".."
}

/// Folder levels above the executable's folder searched for a checkout's `models/`: a build in
/// `target/release/` or `target/<triple>/release/`.
const BUILD_TREE_DEPTH: usize = 3;

/// The folders [`default_models_search`] tries, in order: each of `installed`; `share/cdsmvs/models`
/// beside the executable's folder (`<exe dir>/../share/cdsmvs/models`: where the wheel puts them
/// beside its `bin/cdsmvs-run`, and where to put them for `cargo install` or a copied binary);
/// `models/` up to three folders above the executable's (a build inside a checkout); `models/` in
/// the working directory.
pub fn default_models_candidates(search: &ModelsSearch<'_>) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = search.installed.to_vec();
    if let Some(bin) = search.exe.and_then(Path::parent) {
        if let Some(prefix) = bin.parent() {
            dirs.push(prefix.join("share").join("cdsmvs").join("models"));
        }
        dirs.extend(bin.ancestors().skip(1).take(BUILD_TREE_DEPTH).map(|a| a.join("models")));
    }
    if let Some(cwd) = search.cwd {
        dirs.push(cwd.join("models"));
    }
    let mut seen = std::collections::HashSet::new();
    dirs.retain(|d| seen.insert(d.clone()));
    dirs
}

/// The models folder to open. With `explicit` (`--models`, `models=`): a path that exists is
/// that folder (not checked here, [`ModelSet::open`] says what is wrong with it); else a plain
/// name is a fetched set `search.fetched/NAME` (an error saying how to fetch it when it is not
/// there); else the path as given. Without: the first of [`default_models_candidates`] holding a
/// `manifest.json`, else [`Error::Model`] listing every folder tried.
pub fn default_models_search(explicit: Option<&Path>, search: &ModelsSearch<'_>) -> Result<PathBuf> {
    if let Some(dir) = explicit {
        if dir.exists() || !is_plain_name(dir) {
            return Ok(dir.to_path_buf());
        }
        if let Some(fetched) = search.fetched.map(|f| f.join(dir)) {
            if fetched.join("manifest.json").is_file() {
                return Ok(fetched);
            }
        }
        let name = dir.display();
        let known = crate::published::lookup(&name.to_string()).is_some();
        return Err(Error::Model(format!(
            "--models {name}: no such folder{}; {}",
            match search.fetched {
                Some(f) => format!(" and no fetched set {}", f.join(dir).display()),
                None => String::new(),
            },
            if known {
                format!("fetch it with `cdsmvs-run models get {name}`")
            } else {
                format!(
                    "give a model folder, or a published name ({}) after `cdsmvs-run models get NAME`",
                    crate::published::names()
                )
            }
        )));
    }
    let tried = default_models_candidates(search);
    if let Some(dir) = tried.iter().find(|d| d.join("manifest.json").is_file()) {
        return Ok(dir.clone());
    }
    let list: Vec<String> = tried.iter().map(|d| d.display().to_string()).collect();
    Err(Error::Model(format!(
        "no default models found (looked in: {}); give a folder written by `python -m cdsmvs.export` \
         with --models (Python: Engine(models=...)), or put the default models in one of those folders \
         (see docs/install.md)",
        if list.is_empty() {
            "nowhere: this installation has no default models".to_string()
        } else {
            list.join(", ")
        }
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_manifest(dir: &Path) -> PathBuf {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("manifest.json"), "{}").unwrap();
        dir.to_path_buf()
    }

    #[test]
    fn explicit_first_then_installed_then_beside_the_binary_then_build_tree_then_cwd() {
        let t = tempfile::tempdir().unwrap();
        let exe = t.path().join("x/prefix/bin/cdsmvs-run");
        let installed = vec![t.path().join("site/share/cdsmvs/models")];
        let cwd = t.path().join("here");
        let search = ModelsSearch { installed: &installed, exe: Some(&exe), cwd: Some(&cwd), fetched: None };
        let want = [
            t.path().join("site/share/cdsmvs/models"),
            t.path().join("x/prefix/share/cdsmvs/models"),
            t.path().join("x/prefix/models"),
            t.path().join("x/models"),
            t.path().join("models"),
            t.path().join("here/models"),
        ];
        assert_eq!(default_models_candidates(&search), want);
        // Each found only once the ones before it are gone.
        for dir in want.iter().rev() {
            with_manifest(dir);
            assert_eq!(&default_models_search(None, &search).unwrap(), dir);
        }
        let other = t.path().join("mine");
        assert_eq!(default_models_search(Some(&other), &search).unwrap(), other);
    }

    #[test]
    fn a_path_then_a_fetched_name_then_an_error_saying_how_to_fetch() {
        let t = tempfile::tempdir().unwrap();
        let fetched = t.path().join("data/cdsmvs/models");
        let search = ModelsSearch { fetched: Some(&fetched), ..ModelsSearch::default() };
        let name = Path::new("both_dtu_blended");
        let err = default_models_search(Some(name), &search).unwrap_err().to_string();
        assert!(err.contains("cdsmvs-run models get both_dtu_blended"), "{err}");
        let err = default_models_search(Some(Path::new("mine")), &search).unwrap_err().to_string();
        assert!(err.contains("a published name (both_dtu_blended, dtu_only"), "{err}");
        with_manifest(&fetched.join("both_dtu_blended"));
        assert_eq!(default_models_search(Some(name), &search).unwrap(), fetched.join("both_dtu_blended"));
        // A folder of that name in the working directory is a path: it wins.
        let here = std::env::current_dir().unwrap().join("both_dtu_blended");
        assert!(!here.exists());
        // Paths with a separator are never names.
        let p = Path::new("some/where");
        assert_eq!(default_models_search(Some(p), &search).unwrap(), p);
        assert_eq!(
            fetched_models_root(Some(Path::new("/x")), Some(Path::new("/home/u"))).unwrap(),
            Path::new("/x/cdsmvs/models")
        );
        assert_eq!(
            fetched_models_root(Some(Path::new("rel")), Some(Path::new("/home/u"))).unwrap(),
            Path::new("/home/u/.local/share/cdsmvs/models")
        );
        assert_eq!(fetched_models_root(None, None), None);
    }

    #[test]
    fn nothing_found_names_every_folder_tried() {
        let t = tempfile::tempdir().unwrap();
        let exe = t.path().join("a/b/c/d/bin/cdsmvs-run");
        let search = ModelsSearch { exe: Some(&exe), ..ModelsSearch::default() };
        let err = default_models_search(None, &search).unwrap_err().to_string();
        for dir in default_models_candidates(&search) {
            assert!(err.contains(&dir.display().to_string()), "{err}");
        }
        assert!(err.contains("--models"), "{err}");
        let err = default_models_search(None, &ModelsSearch::default()).unwrap_err().to_string();
        assert!(err.contains("no default models"), "{err}");
    }
}
