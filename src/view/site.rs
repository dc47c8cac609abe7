//! The viewer's site: what each URL path is. The server answers these paths and nothing else, and
//! the export writes every one of them to a folder; no path names a file on disk, so no request
//! can reach a file the viewer does not serve.
//!
//! - `index.html` (also `/`), `viewer.js`, `viewer.css`: the page ([`super::assets`]);
//! - `data/meta.json`: the cloud's box, levels and up direction, and the views' cameras;
//! - `data/level/K.bin`: level `K` of the pyramid ([`super::lod::encode_level`]);
//! - `data/view/I/{image,depth,conf1,conf2,conf3,mask}.png` and `data/view/I/stats.json`.

use std::borrow::Cow;
use std::sync::Arc;

use serde_json::json;

use super::{assets, thumbs, Viewer};
use crate::error::Result;

/// A page's bytes and content type.
#[derive(Debug, Clone)]
pub struct Page {
    pub body: Body,
    pub mime: &'static str,
}

/// Bytes built into the binary, or made for this viewer.
#[derive(Debug, Clone)]
pub enum Body {
    Static(&'static [u8]),
    Shared(Arc<Vec<u8>>),
}

impl Body {
    pub fn bytes(&self) -> &[u8] {
        match self {
            Body::Static(b) => b,
            Body::Shared(b) => b,
        }
    }
}

const PICTURES: [&str; 6] = ["image", "depth", "conf1", "conf2", "conf3", "mask"];

/// A decimal index below `len` (digits only: no sign, no spaces, no leading zeros but `0`).
fn index(text: &str, len: usize) -> Option<usize> {
    let plain = !text.is_empty()
        && text.len() <= 9
        && text.bytes().all(|b| b.is_ascii_digit())
        && (text == "0" || !text.starts_with('0'));
    plain.then(|| text.parse().ok()).flatten().filter(|&i| i < len)
}

fn page(body: Vec<u8>, mime: &'static str) -> Page {
    Page { body: Body::Shared(Arc::new(body)), mime }
}

/// The page at `path` (without the leading `/` and query), `Ok(None)` when the site has none.
/// Errors are those of reading a view's files.
pub fn resolve(viewer: &Viewer, path: &str) -> Result<Option<Page>> {
    let fixed = |b: &'static str, mime| Ok(Some(Page { body: Body::Static(b.as_bytes()), mime }));
    match path {
        "" | "index.html" => return fixed(assets::INDEX_HTML, "text/html; charset=utf-8"),
        "viewer.js" => return fixed(assets::VIEWER_JS, "text/javascript; charset=utf-8"),
        "viewer.css" => return fixed(assets::VIEWER_CSS, "text/css; charset=utf-8"),
        "data/meta.json" => return Ok(Some(page(meta(viewer).into_bytes(), "application/json"))),
        _ => {}
    }
    let parts: Vec<&str> = path.split('/').collect();
    match parts.as_slice() {
        ["data", "level", file] => {
            let Some(k) = file.strip_suffix(".bin").and_then(|k| index(k, viewer.lod.levels.len())) else {
                return Ok(None);
            };
            // The level's bytes are shared with the pyramid, not copied per request.
            let bytes = viewer.picture(&format!("level{k}"), || Ok(viewer.lod.levels[k].clone()))?;
            Ok(Some(Page { body: Body::Shared(bytes), mime: "application/octet-stream" }))
        }
        ["data", "view", i, file] => {
            let Some(i) = index(i, viewer.views.len()) else { return Ok(None) };
            if *file == "stats.json" {
                return Ok(Some(page(stats(viewer, i)?.into_bytes(), "application/json")));
            }
            let Some(kind) = file.strip_suffix(".png").filter(|k| PICTURES.contains(k)) else {
                return Ok(None);
            };
            Ok(picture(viewer, i, kind)?.map(|b| Page { body: Body::Shared(b), mime: "image/png" }))
        }
        _ => Ok(None),
    }
}

/// Every path of the site (what the export writes).
pub fn paths(viewer: &Viewer) -> Vec<String> {
    let mut out: Vec<String> =
        ["index.html", "viewer.js", "viewer.css", "data/meta.json"].iter().map(|s| s.to_string()).collect();
    out.extend((0..viewer.lod.levels.len()).map(|k| format!("data/level/{k}.bin")));
    for (i, v) in viewer.views.iter().enumerate() {
        out.push(format!("data/view/{i}/stats.json"));
        for kind in available(v) {
            out.push(format!("data/view/{i}/{kind}.png"));
        }
    }
    out
}

/// The pictures a view has.
fn available(v: &super::ViewEntry) -> Vec<Cow<'static, str>> {
    let mut out: Vec<Cow<'static, str>> = Vec::new();
    if v.image.is_some() || v.colors.is_some() {
        out.push("image".into());
    }
    if v.depth.is_some() {
        out.push("depth".into());
    }
    out.extend((1..=v.confidence.len()).map(|s| Cow::Owned(format!("conf{s}"))));
    if v.mask.is_some() {
        out.push("mask".into());
    }
    out
}

fn picture(viewer: &Viewer, i: usize, kind: &str) -> Result<Option<Arc<Vec<u8>>>> {
    let v = &viewer.views[i];
    let side = thumbs::THUMB_SIDE;
    let key = format!("{i}/{kind}");
    let made = match kind {
        "image" => match v.image.as_ref().or(v.colors.as_ref()) {
            Some(p) => viewer.picture(&key, || thumbs::rgb_png(&crate::io::images::load_rgb8(p)?, side))?,
            None => return Ok(None),
        },
        "depth" => match v.load_depth()? {
            Some(d) => viewer.picture(&key, || thumbs::depth_png(d.view(), side))?,
            None => return Ok(None),
        },
        "mask" => match &v.mask {
            Some(m) => viewer.picture(&key, || thumbs::mask_png(&m.load()?, side))?,
            None => return Ok(None),
        },
        conf => {
            let s: usize = conf.trim_start_matches("conf").parse().unwrap_or(0);
            match v.confidence.get(s.wrapping_sub(1)) {
                Some(p) => viewer.picture(&key, || {
                    thumbs::confidence_png(crate::io::depth_maps::read_pfm(p)?.view(), side)
                })?,
                None => return Ok(None),
            }
        }
    };
    Ok(Some(made))
}

fn stats(viewer: &Viewer, i: usize) -> Result<String> {
    let v = &viewer.views[i];
    let depth = v.load_depth()?;
    let valid = depth.as_ref().map(|d| d.iter().filter(|x| x.is_finite() && **x > 0.0).count());
    let range = depth.as_ref().and_then(|d| thumbs::depth_range(d.view()));
    let median_conf = match (&depth, v.load_last_confidence()?) {
        (Some(d), Some(c)) => {
            let (h, w) = d.dim();
            let (ch, cw) = c.dim();
            let mut vals: Vec<f32> = d
                .indexed_iter()
                .filter(|(_, x)| x.is_finite() && **x > 0.0)
                .map(|((y, x), _)| c[[(y * ch / h).min(ch - 1), (x * cw / w).min(cw - 1)]])
                .filter(|c| c.is_finite())
                .collect();
            let mid = vals.len() / 2;
            (!vals.is_empty()).then(|| *vals.select_nth_unstable_by(mid, f32::total_cmp).1)
        }
        _ => None,
    };
    let confirmed = viewer.lod.header.support_per_view.get(i).copied();
    Ok(json!({
        "name": v.name,
        "width": v.width,
        "height": v.height,
        "pixels": v.width * v.height,
        "valid_pixels": valid,
        "depth_range": range.map(|(a, b)| [a, b]),
        "median_confidence": median_conf,
        "cloud_points_confirmed": confirmed,
    })
    .to_string())
}

fn meta(viewer: &Viewer) -> String {
    let h = &viewer.lod.header;
    let views: Vec<_> = viewer
        .views
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let k: Vec<f64> = (0..9).map(|j| v.camera.k[(j / 3, j % 3)]).collect();
            let r: Vec<f64> = (0..9).map(|j| v.camera.extrinsic[(j / 3, j % 3)]).collect();
            let t: Vec<f64> = (0..3).map(|j| v.camera.extrinsic[(j, 3)]).collect();
            let c = v.camera.center();
            json!({
                "index": i,
                "name": v.name,
                "width": v.width,
                "height": v.height,
                "k": k,
                "r": r,
                "t": t,
                "center": [c.x, c.y, c.z],
                "pictures": available(v),
            })
        })
        .collect();
    json!({
        "title": viewer.title,
        "points": h.points,
        "levels": h.levels,
        "bytes_per_point": super::lod::BYTES_PER_POINT,
        "bbox_min": h.bbox_min,
        "bbox_max": h.bbox_max,
        "has_normals": h.has_normals,
        "has_colors": h.has_colors,
        "has_confidence": h.has_confidence,
        "up": viewer.up,
        "views": views,
    })
    .to_string()
}

#[cfg(test)]
mod tests {
    use super::index;

    #[test]
    fn indices_are_plain_and_in_range() {
        assert_eq!(index("0", 3), Some(0));
        assert_eq!(index("2", 3), Some(2));
        for bad in ["3", "", "-1", "+1", "01", " 1", "1e2", "99999999999", "..", "%31"] {
            assert_eq!(index(bad, 3), None, "{bad:?}");
        }
    }
}
