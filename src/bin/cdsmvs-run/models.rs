//! `cdsmvs-run models get NAME` and `cdsmvs-run models list`: the published weights fetched into
//! the user's data folder, and every model set the command can find; and the one-line notice
//! that the project's own weights are running on photographs.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result};
use cdsmvs::fetch::{self, FetchOptions, PUBLISHED};
use cdsmvs::io::models::{
    default_models_candidates, default_models_search, fetched_models_root, ModelSet, ModelsSearch,
};
use cdsmvs::scene::{Scene, SceneKind};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Debug, Args)]
pub(crate) struct ModelsCmd {
    #[command(subcommand)]
    action: Action,
}

#[derive(Debug, Subcommand)]
enum Action {
    /// Download a published checkpoint of the authors (both_dtu_blended, dtu_only,
    /// fine_tuning_on_blended), check its SHA-256 and turn it into a model set for --models NAME.
    Get(GetArgs),
    /// Every model set this command can find: where it is, what it was trained on, its terms.
    List(ListArgs),
}

#[derive(Debug, Args)]
struct GetArgs {
    /// both_dtu_blended (the paper's best), dtu_only or fine_tuning_on_blended.
    name: String,
    /// Where pretrained/NAME/FILE lives: https://, http:// or file:// [default: the authors' repository].
    #[arg(long)]
    base_url: Option<String>,
    /// Folder to put the set in, as DIR/NAME [default: $XDG_DATA_HOME/cdsmvs/models, else
    /// ~/.local/share/cdsmvs/models].
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Seconds each file may take in all before the download is given up.
    #[arg(long, default_value_t = 600.0)]
    deadline: f64,
    /// Bytes per second each --rate-window must bring, else the download is given up.
    #[arg(long, default_value_t = 4096)]
    min_rate: u64,
    /// Seconds over which --min-rate is measured (and the longest wait for a first answer).
    #[arg(long, default_value_t = 30.0)]
    rate_window: f64,
    /// No progress bar; print only the set's folder.
    #[arg(short, long)]
    quiet: bool,
    /// More log output (-v info, -vv debug).
    #[arg(short, long, action = clap::ArgAction::Count)]
    pub(crate) verbose: u8,
}

#[derive(Debug, Args)]
struct ListArgs {
    /// Folder of fetched sets [default: as for `models get`].
    #[arg(long)]
    dir: Option<PathBuf>,
    /// More log output (-v info, -vv debug).
    #[arg(short, long, action = clap::ArgAction::Count)]
    pub(crate) verbose: u8,
}

impl ModelsCmd {
    pub(crate) fn verbose(&self) -> u8 {
        match &self.action {
            Action::Get(a) => a.verbose,
            Action::List(a) => a.verbose,
        }
    }
}

/// The folder of fetched sets: the binary reads XDG_DATA_HOME and HOME, the library gets paths.
pub(crate) fn fetched_root() -> Option<PathBuf> {
    let xdg = std::env::var_os("XDG_DATA_HOME").filter(|v| !v.is_empty()).map(PathBuf::from);
    let home = std::env::var_os("HOME").filter(|v| !v.is_empty()).map(PathBuf::from);
    fetched_models_root(xdg.as_deref(), home.as_deref())
}

fn root_or(dir: Option<&Path>) -> Result<PathBuf> {
    dir.map(Path::to_path_buf)
        .or_else(fetched_root)
        .context("no folder for fetched models: HOME and XDG_DATA_HOME are unset; give --dir DIR")
}

fn seconds(name: &str, s: f64) -> Result<Duration> {
    Duration::try_from_secs_f64(s)
        .ok()
        .filter(|d| !d.is_zero())
        .with_context(|| format!("--{name} {s}: give a positive number of seconds"))
}

/// The installed default set, whose graphs (and `recipe.json`) a fetched set is made from.
fn template() -> Result<PathBuf> {
    let (exe, cwd) = (std::env::current_exe().ok(), std::env::current_dir().ok());
    let search = ModelsSearch { exe: exe.as_deref(), cwd: cwd.as_deref(), ..ModelsSearch::default() };
    let candidates = default_models_candidates(&search);
    let found = candidates.iter().find(|d| d.join(cdsmvs::reweight::RECIPE_FILE).is_file());
    found.cloned().with_context(|| {
        let list: Vec<String> = candidates.iter().map(|d| d.display().to_string()).collect();
        format!(
            "no installed model set with a recipe.json (looked in: {}); the fetched weights are put into \
             the installed graphs: reinstall cdsmvs-run with its share/cdsmvs/models (docs/install.md)",
            list.join(", ")
        )
    })
}

fn get(a: GetArgs) -> Result<()> {
    let opts = FetchOptions {
        base_url: a.base_url.clone().unwrap_or_else(|| fetch::DEFAULT_BASE_URL.into()),
        deadline: seconds("deadline", a.deadline)?,
        min_rate: a.min_rate,
        window: seconds("rate-window", a.rate_window)?,
    };
    let root = root_or(a.dir.as_deref())?;
    let template = template()?;
    let bar = if a.quiet { ProgressBar::hidden() } else { ProgressBar::new(0) };
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {bytes}/{total_bytes} ({bytes_per_sec}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let mut progress = |file: &str, got: u64, total: u64| {
        bar.set_length(total);
        bar.set_position(got);
        bar.set_message(file.to_string());
    };
    let fetched = fetch::get(&a.name, &root, &template, &opts, &mut progress);
    bar.finish_and_clear();
    let fetched = fetched?;
    if !a.quiet {
        if fetched.already {
            eprintln!("{} is already there and checked", a.name);
        } else {
            eprintln!(
                "fetched {} ({:.1} MB in {:.1} s) and made it a model set; run with --models {}",
                a.name,
                fetched.bytes as f64 / 1e6,
                fetched.seconds,
                if root_or(None).ok().as_deref() == Some(root.as_path()) {
                    a.name.clone()
                } else {
                    fetched.dir.display().to_string()
                }
            );
        }
    }
    println!("{}", fetched.dir.display());
    Ok(())
}

/// What a set's manifest says it was trained on, and its terms.
fn describe(set: &ModelSet) -> (String, String) {
    if let Some(s) = set.source() {
        return (s.trained_on.clone(), s.terms.clone());
    }
    let raw: serde_json::Value = std::fs::read_to_string(set.dir.join("manifest.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let data = raw["training_data"]
        .as_array()
        .map(|a| a.iter().filter_map(|d| d["name"].as_str()).collect::<Vec<_>>().join("; "))
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| format!("unknown (checkpoint {})", set.manifest.checkpoint));
    let terms = raw["terms"].as_str().unwrap_or("not stated in its manifest").to_string();
    (data, terms)
}

fn list(a: ListArgs) -> Result<()> {
    let root = root_or(a.dir.as_deref()).ok();
    let (exe, cwd) = (std::env::current_exe().ok(), std::env::current_dir().ok());
    let search = ModelsSearch { exe: exe.as_deref(), cwd: cwd.as_deref(), ..ModelsSearch::default() };
    let mut rows = Vec::new();
    if let Ok(dir) = default_models_search(None, &search) {
        match ModelSet::open(&dir) {
            Ok(set) => rows.push(("(default)".to_string(), set)),
            Err(e) => eprintln!("warning: the default set {} does not open: {e}", dir.display()),
        }
    }
    if let Some(root) = &root {
        rows.extend(fetch::list(root));
    }
    for (name, set) in &rows {
        let (data, terms) = describe(set);
        println!("{name}\n  where: {}\n  trained on: {data}\n  terms: {terms}", set.dir.display());
    }
    let fetched: Vec<&str> = rows.iter().map(|(n, _)| n.as_str()).collect();
    let missing: Vec<&str> = PUBLISHED.iter().map(|p| p.name).filter(|n| !fetched.contains(n)).collect();
    if !missing.is_empty() {
        println!(
            "not fetched (cdsmvs-run models get NAME{}): {}",
            root.as_ref().map(|r| format!(", into {}", r.display())).unwrap_or_default(),
            missing.join(", ")
        );
    }
    Ok(())
}

pub(crate) fn run(cmd: ModelsCmd) -> Result<()> {
    match cmd.action {
        Action::Get(a) => get(a),
        Action::List(a) => list(a),
    }
}

/// Whether `scene` holds photographs: any COLMAP or Middlebury scene, and an MVSNet folder
/// without the marker our synthetic generator writes (`synthetic.json`, as in examples/synthetic).
fn is_photographs(scene_path: &Path, scene: &Scene) -> bool {
    match cdsmvs::scene::detect(scene_path) {
        Ok(SceneKind::Mvsnet) => !scene.root.join("synthetic.json").is_file(),
        Ok(_) => true,
        Err(_) => false,
    }
}

/// The gap measured on the Strecha entry-P10 facade (issue 35): fused points with each set.
pub(crate) const NOTICE: &str = "note: these are the project's own weights, trained without DTU or BlendedMVS; \
on photographs the paper's are far better (Strecha entry-P10: 115,793 fused points with these, 1,551,822 with \
the published both_dtu_blended). Get them with `cdsmvs-run models get both_dtu_blended` and run with \
--models both_dtu_blended (-q hides this note)";

/// The one-line notice on stderr when the project's weights (a set with a training record and no
/// published source) run on photographs; not under `-q`.
pub(crate) fn weights_notice(scene_path: &Path, scene: &Scene, models: &ModelSet, quiet: bool) {
    let ours = models.manifest.training.is_some() && models.source().is_none();
    if !quiet && ours && is_photographs(scene_path, scene) {
        eprintln!("{NOTICE}");
    }
}
