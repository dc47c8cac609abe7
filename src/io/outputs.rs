//! Output paths checked before any work: a run that cannot write its results should say so
//! before it spends minutes on depth maps. Each check also removes the temporary files of our
//! naming ([`crate::io::atomic`]) an interrupted earlier run left where this one writes.

use std::fs::OpenOptions;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::atomic::{remove_stale_temps, remove_stale_temps_of, temp_path};

fn refuse(option: &str, path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Output { path: path.to_path_buf(), msg: format!("{option}: {msg}") }
}

/// Creates and removes a temporary file in `dir`, to learn whether files can be created there.
fn probe(option: &str, dir: &Path, target: &Path) -> Result<()> {
    let tmp = temp_path(&dir.join(".cdsmvs-write-check"));
    match OpenOptions::new().write(true).create_new(true).open(&tmp) {
        Ok(f) => {
            drop(f);
            let _ = std::fs::remove_file(&tmp);
            Ok(())
        }
        Err(e) => Err(refuse(option, target, format!("files cannot be created in {}: {e}", dir.display()))),
    }
}

/// The nearest folder of `path` (itself included) that exists.
fn existing_ancestor(path: &Path) -> PathBuf {
    let mut p = path;
    loop {
        if p.as_os_str().is_empty() {
            return PathBuf::from(".");
        }
        if p.exists() {
            return p.to_path_buf();
        }
        match p.parent() {
            Some(q) => p = q,
            None => return PathBuf::from("."),
        }
    }
}

/// Checks an output file (`option` names it in the error, e.g. `--out`): not a folder, in an
/// existing folder where files can be created. Stale temporary files of it are removed.
pub fn check_output_file(option: &str, path: &Path) -> Result<()> {
    if path.file_name().is_none() {
        return Err(refuse(option, path, "not a file name"));
    }
    if path.is_dir() {
        return Err(refuse(
            option,
            path,
            format!("is a folder; name a file, e.g. {}", path.join("fused.ply").display()),
        ));
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !dir.is_dir() {
        let what = if dir.exists() { "is not a folder" } else { "does not exist" };
        return Err(refuse(option, path, format!("{} {what}; create it first", dir.display())));
    }
    if path.exists() {
        OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| refuse(option, path, format!("exists and cannot be replaced: {e}")))?;
    }
    probe(option, &dir, path)?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    remove_stale_temps_of(&dir, Some(&name))?;
    // The vertex body of a streamed PLY ([`crate::io::ply_stream`]).
    remove_stale_temps_of(&dir, Some(&format!("{name}.body")))?;
    Ok(())
}

/// Checks an output folder (`option` names it): a folder, or a path whose nearest existing
/// ancestor is a folder where files can be created (the folder is not created here). Stale
/// temporary files in it and its subfolders (two levels: a COLMAP workspace's `stereo/depth_maps`)
/// are removed. Returns how many were.
pub fn check_output_dir(option: &str, path: &Path) -> Result<usize> {
    if path.exists() && !path.is_dir() {
        return Err(refuse(option, path, "exists and is not a folder"));
    }
    let base = existing_ancestor(path);
    if !base.is_dir() {
        return Err(refuse(option, path, format!("{} is not a folder", base.display())));
    }
    probe(option, &base, path)?;
    if !path.is_dir() {
        return Ok(0);
    }
    let mut removed = 0;
    let mut dirs = vec![(path.to_path_buf(), 0)];
    while let Some((d, depth)) = dirs.pop() {
        removed += remove_stale_temps(&d)?.len();
        if depth < 2 {
            let entries = std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))?;
            for e in entries.flatten() {
                if e.file_type().is_ok_and(|t| t.is_dir()) {
                    dirs.push((e.path(), depth + 1));
                }
            }
        }
    }
    Ok(removed)
}

/// `path` made absolute with its symbolic links resolved, also when it does not exist yet: its
/// nearest existing ancestor canonicalized, then the rest with `.` and `..` applied.
fn resolved(path: &Path) -> PathBuf {
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir().map(|d| d.join(path)).unwrap_or_else(|_| path.to_path_buf())
    };
    let mut base = abs.as_path();
    let mut rest = Vec::new();
    let canon = loop {
        if let Ok(c) = base.canonicalize() {
            break c;
        }
        match (base.parent(), base.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                base = parent;
            }
            // `..` or the root: keep what is left as it is.
            _ => break base.to_path_buf(),
        }
    };
    let mut out = canon;
    for part in rest.iter().rev() {
        match part.to_str() {
            Some("..") => {
                out.pop();
            }
            Some(".") => {}
            _ => out.push(part),
        }
    }
    out
}

/// The inputs of a run (files and folders) resolved once, to check outputs against.
#[derive(Debug, Clone, Default)]
pub struct Inputs {
    paths: Vec<(PathBuf, PathBuf)>,
    /// Folders a scene reads by listing or by name (its images', its masks'): no output folder may
    /// be one of them, or its files would be read as images or masks by the next run.
    folders: Vec<(PathBuf, PathBuf)>,
}

fn with_resolved<P: AsRef<Path>>(paths: impl IntoIterator<Item = P>) -> Vec<(PathBuf, PathBuf)> {
    paths.into_iter().map(|p| (p.as_ref().to_path_buf(), resolved(p.as_ref()))).collect()
}

impl Inputs {
    /// `paths` (files or folders: a scene's [`crate::Scene::input_files`], a models folder, a
    /// depth store's own files) as given and resolved.
    pub fn new<P: AsRef<Path>>(paths: impl IntoIterator<Item = P>) -> Self {
        Self { paths: with_resolved(paths), folders: Vec::new() }
    }

    /// The inputs of `scene`: its files ([`crate::Scene::input_files`]) and the folders of its
    /// images and masks ([`crate::Scene::input_folders`]).
    pub fn of_scene(scene: &crate::Scene) -> Self {
        Self { paths: with_resolved(scene.input_files()), folders: with_resolved(scene.input_folders()) }
    }

    /// Adds more inputs.
    pub fn extend<P: AsRef<Path>>(&mut self, paths: impl IntoIterator<Item = P>) {
        self.paths.extend(with_resolved(paths));
    }

    /// Adds folders of images or masks (see [`Inputs::of_scene`]).
    pub fn extend_folders<P: AsRef<Path>>(&mut self, folders: impl IntoIterator<Item = P>) {
        self.folders.extend(with_resolved(folders));
    }

    /// The image or mask folder that `dir` is, as given.
    fn folder(&self, dir: &Path) -> Option<&Path> {
        let d = resolved(dir);
        self.folders.iter().find(|(_, r)| *r == d).map(|(p, _)| p.as_path())
    }

    /// The input that `output` is or lies inside, as given.
    fn holding(&self, output: &Path) -> Option<&Path> {
        let out = resolved(output);
        self.paths.iter().find(|(_, r)| out.starts_with(r)).map(|(p, _)| p.as_path())
    }

    /// The first input inside the folder `dir` (or `dir` itself), as given.
    fn inside(&self, dir: &Path) -> Option<&Path> {
        let d = resolved(dir);
        self.paths.iter().find(|(_, r)| r.starts_with(&d)).map(|(p, _)| p.as_path())
    }
}

/// Refuses an output file (`option` names it) that is, or lies inside, one of `inputs`: writing it
/// would destroy an input. The error names both paths.
pub fn check_not_input(option: &str, path: &Path, inputs: &Inputs) -> Result<()> {
    match inputs.holding(path) {
        Some(input) => Err(refuse(
            option,
            path,
            format!(
                "is the input {} or lies inside it, and writing it would overwrite the input; name another file",
                input.display()
            ),
        )),
        None => Ok(()),
    }
}

/// [`check_not_input`] for each of the files a writer makes (`files`).
pub fn check_files_not_input(
    option: &str,
    files: impl IntoIterator<Item = PathBuf>,
    inputs: &Inputs,
) -> Result<()> {
    files.into_iter().try_for_each(|f| check_not_input(option, &f, inputs))
}

/// Refuses an output folder (`option` names it) that lies inside an input, or that holds one (a
/// writer of a whole tree, such as a COLMAP workspace, would write over or beside it). The error
/// names both paths.
pub fn check_dir_not_input(option: &str, dir: &Path, inputs: &Inputs) -> Result<()> {
    check_not_input(option, dir, inputs)?;
    match inputs.inside(dir) {
        Some(input) => Err(refuse(
            option,
            dir,
            format!("holds the input {}; write the outputs to a folder of their own", input.display()),
        )),
        None => Ok(()),
    }
}

/// What an output writes at its path.
#[derive(Debug, Clone, PartialEq)]
pub enum OutputKind {
    /// One file (`--out`, `--report`).
    File,
    /// These files, directly in the folder at the path (`--depth-dir`: each view's depth files;
    /// the depth store's own files).
    Files(Vec<PathBuf>),
    /// A folder it fills, subfolders included (`--colmap-workspace`, `--sparse-out`): every path
    /// inside it is the output's.
    Tree,
}

/// One output of a run: the option that names it (for messages), its path and what it writes.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub option: &'static str,
    pub path: PathBuf,
    pub kind: OutputKind,
}

impl Output {
    pub fn file(option: &'static str, path: impl Into<PathBuf>) -> Self {
        Self { option, path: path.into(), kind: OutputKind::File }
    }

    pub fn files(
        option: &'static str,
        dir: impl Into<PathBuf>,
        files: impl IntoIterator<Item = PathBuf>,
    ) -> Self {
        Self { option, path: dir.into(), kind: OutputKind::Files(files.into_iter().collect()) }
    }

    pub fn tree(option: &'static str, dir: impl Into<PathBuf>) -> Self {
        Self { option, path: dir.into(), kind: OutputKind::Tree }
    }

    /// Against the inputs: a file output is no input; a folder output is no image or mask folder,
    /// none of its files is an input, and a tree holds no input.
    fn check_inputs(&self, inputs: &Inputs) -> Result<()> {
        // An input it would replace first: the more direct reason.
        match &self.kind {
            OutputKind::File => check_not_input(self.option, &self.path, inputs)?,
            OutputKind::Files(files) => check_files_not_input(self.option, files.iter().cloned(), inputs)?,
            OutputKind::Tree => check_dir_not_input(self.option, &self.path, inputs)?,
        }
        if let (OutputKind::Files(_) | OutputKind::Tree, Some(folder)) =
            (&self.kind, inputs.folder(&self.path))
        {
            return Err(refuse(
                self.option,
                &self.path,
                format!(
                    "is the scene's folder of images or masks {}; its files would be read as images or masks by \
                     the next run: write the outputs to a folder of their own",
                    folder.display()
                ),
            ));
        }
        Ok(())
    }

    /// The path of this output's that `other` writes too, if any (paths resolved).
    fn overlap(&self, other: &Output) -> Option<PathBuf> {
        use OutputKind::*;
        let (a, b) = (resolved(&self.path), resolved(&other.path));
        let files = |o: &Output| match &o.kind {
            Files(f) => f.iter().map(|p| resolved(p)).collect::<Vec<_>>(),
            _ => Vec::new(),
        };
        match (&self.kind, &other.kind) {
            // A file where a folder output makes its folder, or a file of a folder output.
            (File, File) => (a == b).then_some(a),
            (File, Files(_)) => (a == b || files(other).contains(&a)).then_some(a),
            (Files(_), File) => other.overlap(self),
            (File, Tree) | (Files(_), Tree) => (a.starts_with(&b)).then_some(a),
            (Tree, File) | (Tree, Files(_)) => other.overlap(self),
            (Files(_), Files(_)) => {
                let theirs = files(other);
                files(self).into_iter().find(|f| theirs.contains(f))
            }
            (Tree, Tree) => (a.starts_with(&b) || b.starts_with(&a)).then_some(a),
        }
    }
}

/// No file of a `Files` output is written twice, nor two that differ only in letter case: those
/// are one file on a case-insensitive file system (macOS, Windows, a FAT or exFAT disk), where one
/// view's outputs would silently replace another's.
fn check_files_apart(o: &Output, files: &[PathBuf]) -> Result<()> {
    let mut seen: std::collections::HashMap<String, PathBuf> = std::collections::HashMap::new();
    for f in files.iter().map(|f| resolved(f)) {
        let folded = f.to_string_lossy().to_lowercase();
        let Some(other) = seen.insert(folded, f.clone()) else { continue };
        let msg = if other == f {
            format!(
                "{} would be written twice (two views whose names give the same file); rename one image",
                f.display()
            )
        } else {
            format!(
                "{} and {} differ only in letter case: on a case-insensitive file system (macOS, Windows, FAT) \
                 they are one file and one view's output would replace the other's; rename one image",
                other.display(),
                f.display()
            )
        };
        return Err(refuse(o.option, &o.path, msg));
    }
    Ok(())
}

/// Checks a run's outputs before any work: none is or lies in an input (see [`Output::check_inputs`]
/// and [`check_not_input`]), and none writes a path another writes (`--out X/cameras.bin
/// --sparse-out X`, `--out WS/fused.ply --colmap-workspace WS`). A new output of a command is one
/// more entry in `outputs`.
pub fn check_outputs(outputs: &[Output], inputs: &Inputs) -> Result<()> {
    for o in outputs {
        o.check_inputs(inputs)?;
        if let OutputKind::Files(files) = &o.kind {
            check_files_apart(o, files)?;
        }
    }
    for (i, a) in outputs.iter().enumerate() {
        for b in &outputs[i + 1..] {
            if let Some(p) = a.overlap(b) {
                let msg = if p == resolved(&a.path) && p == resolved(&b.path) {
                    format!("{} names the same path; give each output its own", b.option)
                } else {
                    format!(
                        "{} {} writes {} too, and one output would replace the other; give each output its own \
                         path (a folder output's folder is its own)",
                        b.option,
                        b.path.display(),
                        p.display()
                    )
                };
                return Err(refuse(a.option, &a.path, msg));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_files() {
        let dir = tempfile::tempdir().unwrap();
        check_output_file("--out", &dir.path().join("a.ply")).unwrap();
        let e = check_output_file("--out", dir.path()).unwrap_err().to_string();
        assert!(e.contains("--out: is a folder"), "{e}");
        let e = check_output_file("--out", &dir.path().join("no/a.ply")).unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
        if Path::new("/proc/self").exists() {
            let e = check_output_file("--out", Path::new("/proc/x.ply")).unwrap_err().to_string();
            assert!(e.contains("files cannot be created in /proc"), "{e}");
        }
        // Nothing is left by the checks.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        // A killed run's temporary files of this output, the streamed PLY's body included, go.
        if cfg!(target_os = "linux") {
            for stale in [".a.ply.tmp.999999999.0", ".a.ply.body.tmp.999999999.1"] {
                std::fs::write(dir.path().join(stale), b"x").unwrap();
            }
            std::fs::write(dir.path().join(".b.ply.body.tmp.999999999.1"), b"x").unwrap();
            check_output_file("--out", &dir.path().join("a.ply")).unwrap();
            let left: Vec<String> = std::fs::read_dir(dir.path())
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            assert_eq!(left, [".b.ply.body.tmp.999999999.1"], "another output's are left");
        }
    }

    #[test]
    fn files_that_differ_only_in_letter_case_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("depth");
        let out = Output::files("--depth-dir", &d, [d.join("A.pfm"), d.join("b.pfm"), d.join("a.pfm")]);
        let e = check_outputs(&[out], &Inputs::default()).unwrap_err().to_string();
        assert!(e.contains("A.pfm and") && e.contains("a.pfm differ only in letter case"), "{e}");
        let out = Output::files("--depth-dir", &d, [d.join("A.pfm"), d.join("B.pfm")]);
        check_outputs(&[out], &Inputs::default()).unwrap();
    }

    #[test]
    fn outputs_that_are_or_lie_in_inputs_are_refused_naming_both() {
        let dir = tempfile::tempdir().unwrap();
        let image = dir.path().join("images/0.png");
        std::fs::create_dir_all(image.parent().unwrap()).unwrap();
        std::fs::write(&image, b"png").unwrap();
        let store = dir.path().join("work");
        std::fs::create_dir_all(store.join("depth")).unwrap();
        let inputs = Inputs::new([image.clone(), store.join("depth"), store.join("store.json")]);
        for bad in [
            image.clone(),
            dir.path().join("images/../images/./0.png"),
            store.join("store.json"),
            store.join("depth/0.pfm"),
            store.join("depth/new/x.ply"),
        ] {
            let e = check_not_input("--out", &bad, &inputs).unwrap_err().to_string();
            assert!(e.contains("--out") && e.contains("overwrite the input"), "{e}");
            assert!(e.contains(&bad.display().to_string()), "names the output: {e}");
        }
        let e = check_not_input("--out", &store.join("depth/0.pfm"), &inputs).unwrap_err().to_string();
        assert!(e.contains(&store.join("depth").display().to_string()), "names the input: {e}");
        for fine in [dir.path().join("images/0.ply"), store.join("fused.ply"), dir.path().join("fused.ply")] {
            check_not_input("--out", &fine, &inputs).unwrap();
        }
        // A symbolic link to an input is the input.
        #[cfg(unix)]
        {
            let link = dir.path().join("link.png");
            std::os::unix::fs::symlink(&image, &link).unwrap();
            assert!(check_not_input("--out", &link, &inputs).is_err());
            let dlink = dir.path().join("imgs");
            std::os::unix::fs::symlink(image.parent().unwrap(), &dlink).unwrap();
            assert!(check_not_input("--out", &dlink.join("0.png"), &inputs).is_err());
        }
        let e = check_dir_not_input("--colmap-workspace", dir.path(), &inputs).unwrap_err().to_string();
        assert!(e.contains("holds the input"), "{e}");
        check_dir_not_input("--colmap-workspace", &dir.path().join("ws"), &inputs).unwrap();
    }

    #[test]
    fn outputs_that_write_each_others_paths_are_refused_naming_both() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let none = Inputs::default();
        let depth = |p: &Path| Output::files("--depth-dir", p, [p.join("0.pfm"), p.join("0.png")]);
        let bad: Vec<Vec<Output>> = vec![
            // The case: the cloud lost to the sparse model's cameras.bin.
            vec![Output::file("--out", d.join("x/cameras.bin")), Output::tree("--sparse-out", d.join("x"))],
            vec![
                Output::file("--out", d.join("ws/fused.ply")),
                Output::tree("--colmap-workspace", d.join("ws")),
            ],
            vec![Output::file("--out", d.join("dd/0.png")), depth(&d.join("dd"))],
            vec![Output::file("--out", d.join("dd")), depth(&d.join("dd"))],
            vec![Output::file("--out", d.join("a.ply")), Output::file("--report", d.join("./a.ply"))],
            vec![
                Output::tree("--colmap-workspace", d.join("ws")),
                Output::tree("--sparse-out", d.join("ws/sparse")),
            ],
            vec![Output::tree("--sparse-out", d.join("s")), Output::tree("--colmap-workspace", d.join("s"))],
            vec![depth(&d.join("ws/images")), Output::tree("--colmap-workspace", d.join("ws"))],
        ];
        for outputs in &bad {
            let e = check_outputs(outputs, &none).unwrap_err().to_string();
            assert!(e.contains(outputs[0].option) && e.contains(outputs[1].option), "{e}");
            // Either order.
            let rev: Vec<Output> = outputs.iter().rev().cloned().collect();
            assert!(check_outputs(&rev, &none).is_err(), "{rev:?}");
        }
        let fine = vec![
            Output::file("--out", d.join("fused.ply")),
            depth(&d.join("depth")),
            Output::tree("--colmap-workspace", d.join("ws")),
            Output::tree("--sparse-out", d.join("sparse/0")),
            Output::file("--report", d.join("report.html")),
        ];
        check_outputs(&fine, &none).unwrap();
        // A depth folder that is the scene's image (or mask) folder is refused, whatever it writes.
        let images = d.join("images");
        std::fs::create_dir_all(&images).unwrap();
        let mut inputs = Inputs::new([images.join("0.jpg")]);
        inputs.extend_folders([&images]);
        let e = check_outputs(&[depth(&images)], &inputs).unwrap_err().to_string();
        assert!(e.contains("folder of images or masks"), "{e}");
        let e = check_outputs(&[Output::tree("--sparse-out", d.join("images/."))], &inputs)
            .unwrap_err()
            .to_string();
        assert!(e.contains("holds the input"), "{e}");
        // An image folder without the image files among the inputs is still refused.
        let mut folders_only = Inputs::default();
        folders_only.extend_folders([&images]);
        let e =
            check_outputs(&[Output::tree("--sparse-out", &images)], &folders_only).unwrap_err().to_string();
        assert!(e.contains("folder of images or masks"), "{e}");
        check_outputs(&[depth(&d.join("images/depth"))], &inputs).unwrap();
    }

    #[test]
    fn output_dirs() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(check_output_dir("--depth-dir", &dir.path().join("a/b")).unwrap(), 0);
        assert!(!dir.path().join("a").exists(), "not created");
        let f = dir.path().join("f");
        std::fs::write(&f, b"").unwrap();
        let e = check_output_dir("--depth-dir", &f).unwrap_err().to_string();
        assert!(e.contains("not a folder"), "{e}");
        let e = check_output_dir("--depth-dir", &f.join("sub")).unwrap_err().to_string();
        assert!(e.contains("not a folder"), "{e}");
        let deep = dir.path().join("ws/stereo/depth_maps");
        std::fs::create_dir_all(&deep).unwrap();
        std::fs::write(deep.join(".0.png.geometric.bin.tmp.999999999.3"), b"x").unwrap();
        std::fs::write(dir.path().join("ws/.0.png.tmp.999999999.0"), b"x").unwrap();
        if cfg!(target_os = "linux") {
            assert_eq!(check_output_dir("--colmap-workspace", &dir.path().join("ws")).unwrap(), 2);
            assert_eq!(std::fs::read_dir(&deep).unwrap().count(), 0);
        }
    }
}
