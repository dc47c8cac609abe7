//! MVSNet `pair.txt`: the ranked source views of every reference view.
//!
//! Layout: the view count, then per view a line with its id and a line `n id score id score ...`.
//! Lines without scores (`n id id ...`) are accepted too; blank lines are skipped anywhere.

use std::collections::{HashMap, HashSet};
use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};

/// The sources of one reference view, best first, as ids of the file.
#[derive(Debug, Clone, PartialEq)]
pub struct PairEntry {
    /// Id of the reference view.
    pub reference: u32,
    /// `(source id, score)`, best first; the reference itself is never listed.
    pub sources: Vec<(u32, f32)>,
}

/// The parsed contents of a `pair.txt`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PairList {
    /// One entry per reference view, in file order.
    pub entries: Vec<PairEntry>,
}

/// Reads and parses a `pair.txt`.
pub fn read_pair_file(path: &Path) -> Result<PairList> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_pair(&text, path)
}

/// Parses the text of a `pair.txt`; `path` is only used in messages.
pub fn parse_pair(text: &str, path: &Path) -> Result<PairList> {
    // A UTF-8 byte order mark (some Windows editors write one) is not part of the first line.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.split_whitespace().collect::<Vec<_>>()))
        .filter(|(_, t)| !t.is_empty());
    let last_line = text.lines().count().max(1);

    let Some((line, toks)) = lines.next() else {
        return Err(Error::parse(path, 1, "empty pair file; expected the number of views"));
    };
    let count = single_int(&toks, line, path, "the number of views")?;

    // The count is the file's claim: each view takes two lines, so the text bounds the capacity.
    let mut entries = Vec::with_capacity((count as usize).min(text.len() / 4 + 1));
    let mut seen: HashMap<u32, usize> = HashMap::new();
    for i in 0..count {
        let ended = |what: &str| {
            Error::parse(
                path,
                last_line,
                format!("the file declares {count} views but ends at view {i} ({what} missing)"),
            )
        };
        let (ref_line, toks) = lines.next().ok_or_else(|| ended("its id line"))?;
        let reference = single_int(&toks, ref_line, path, "a reference view id")?;
        if let Some(prev) = seen.insert(reference, ref_line) {
            return Err(Error::parse(
                path,
                ref_line,
                format!("view {reference} is listed a second time (first at line {prev})"),
            ));
        }
        let (line, toks) = lines.next().ok_or_else(|| ended("its source line"))?;
        let sources = parse_sources(&toks, line, path, reference)?;
        entries.push(PairEntry { reference, sources });
    }
    if let Some((line, _)) = lines.next() {
        tracing::warn!("{}:{line}: ignoring text after the {count} views the file declares", path.display());
    }
    Ok(PairList { entries })
}

fn single_int(toks: &[&str], line: usize, path: &Path, what: &str) -> Result<u32> {
    match toks {
        [t] => t
            .parse::<u32>()
            .map_err(|_| Error::parse(path, line, format!("expected {what} (a whole number), found `{t}`"))),
        _ => Err(Error::parse(
            path,
            line,
            format!("expected {what} alone on the line, found `{}`", toks.join(" ")),
        )),
    }
}

fn parse_sources(toks: &[&str], line: usize, path: &Path, reference: u32) -> Result<Vec<(u32, f32)>> {
    let n: usize = toks[0].parse().map_err(|_| {
        Error::parse(
            path,
            line,
            format!("expected the source count of view {reference}, found `{}`", toks[0]),
        )
    })?;
    let rest = &toks[1..];
    let with_scores = if n.checked_mul(2) == Some(rest.len()) {
        true
    } else if rest.len() == n {
        false
    } else {
        return Err(Error::parse(
            path,
            line,
            format!(
                "view {reference} declares {n} sources: expected {} fields (`id score` pairs) or {} (ids only), found {}",
                n.saturating_mul(2),
                n,
                rest.len()
            ),
        ));
    };
    let mut out = Vec::with_capacity(n);
    let mut used = HashSet::new();
    for k in 0..n {
        let (id_tok, score) = if with_scores {
            let s = rest[2 * k + 1];
            let score = s
                .parse::<f32>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| Error::parse(path, line, format!("expected a score, found `{s}`")))?;
            (rest[2 * k], score)
        } else {
            // Without scores, keep the order meaningful: descending from 1.
            (rest[k], (n - k) as f32 / n as f32)
        };
        let id = id_tok
            .parse::<u32>()
            .map_err(|_| Error::parse(path, line, format!("expected a source view id, found `{id_tok}`")))?;
        if id == reference {
            tracing::debug!("{}:{line}: view {id} lists itself as a source; dropped", path.display());
            continue;
        }
        if !used.insert(id) {
            tracing::warn!("{}:{line}: source {id} listed twice; the first is kept", path.display());
            continue;
        }
        out.push((id, score));
    }
    Ok(out)
}

impl PairList {
    /// Maps the ids of the file to view indices. `pairs[i]` gets the sources of view `i`; views the
    /// file does not list as references get no sources. Ids naming no view are dropped with a warning.
    pub fn resolve(
        &self,
        path: &Path,
        index_of: &HashMap<u32, usize>,
        num_views: usize,
    ) -> Vec<Vec<(usize, f32)>> {
        let mut pairs = vec![Vec::new(); num_views];
        for e in &self.entries {
            let Some(&r) = index_of.get(&e.reference).filter(|&&r| r < num_views) else {
                tracing::warn!(
                    "{}: reference view {} has no camera/image in the scene; skipped",
                    path.display(),
                    e.reference
                );
                continue;
            };
            let mut srcs = Vec::with_capacity(e.sources.len());
            for &(id, score) in &e.sources {
                match index_of.get(&id).filter(|&&s| s < num_views) {
                    Some(&s) => srcs.push((s, score)),
                    None => tracing::warn!(
                        "{}: source view {id} of view {} has no camera/image in the scene; dropped",
                        path.display(),
                        e.reference
                    ),
                }
            }
            pairs[r] = srcs;
        }
        pairs
    }
}

/// Formats a pair list in the `pair.txt` layout (always with scores).
pub fn format_pair(list: &PairList) -> String {
    let mut s = format!("{}\n", list.entries.len());
    for e in &list.entries {
        s.push_str(&format!("{}\n{}", e.reference, e.sources.len()));
        for (id, score) in &e.sources {
            s.push_str(&format!(" {id} {score}"));
        }
        s.push('\n');
    }
    s
}

/// Writes a `pair.txt` atomically.
pub fn write_pair_file(path: &Path, list: &PairList) -> Result<()> {
    let text = format_pair(list);
    crate::io::depth_maps::write_atomic(path, |w| {
        w.write_all(text.as_bytes()).map_err(|e| Error::io(path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("pair.txt")
    }

    #[test]
    fn parses_with_and_without_scores() {
        let t = "3\n0\n2 1 0.5 2 0.25\n\n1\n3 0 2 1\n2\n0\n";
        let l = parse_pair(t, p()).unwrap();
        assert_eq!(l.entries.len(), 3);
        assert_eq!(l.entries[0].sources, vec![(1, 0.5), (2, 0.25)]);
        // Self dropped, order kept, synthetic descending scores.
        let ids: Vec<u32> = l.entries[1].sources.iter().map(|s| s.0).collect();
        assert_eq!(ids, vec![0, 2]);
        assert!(l.entries[1].sources[0].1 > l.entries[1].sources[1].1);
        assert!(l.entries[2].sources.is_empty());
        assert_eq!(parse_pair(&format_pair(&l), p()).unwrap().entries[0], l.entries[0]);
    }

    #[test]
    fn errors_name_the_line() {
        let e = parse_pair("2\n0\n2 1 0.5 2\n", p()).unwrap_err().to_string();
        assert!(e.starts_with("pair.txt:3:"), "{e}");
        let e = parse_pair("2\n0\n1 1 0.5\n", p()).unwrap_err().to_string();
        assert!(e.contains("declares 2 views"), "{e}");
        let e = parse_pair("x\n", p()).unwrap_err().to_string();
        assert!(e.starts_with("pair.txt:1:"), "{e}");
    }

    #[test]
    fn resolve_drops_unknown_ids() {
        let l = parse_pair("2\n0\n2 1 0.5 7 0.4\n7\n1 0 0.3\n", p()).unwrap();
        let index: HashMap<u32, usize> = [(0, 0), (1, 1)].into_iter().collect();
        let pairs = l.resolve(p(), &index, 2);
        assert_eq!(pairs, vec![vec![(1, 0.5)], vec![]]);
    }
}
