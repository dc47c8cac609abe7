//! The report's HTML: tables, bar charts as inline SVG, thumbnails as PNG data URIs, inline CSS.
//! Nothing refers to another file or address.

use std::fmt::Write;

use base64::Engine as _;

use super::{RunReport, CONFIDENCE_BINS};

/// Text escaped for HTML.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

fn data_uri(png: &[u8]) -> String {
    format!("data:image/png;base64,{}", base64::engine::general_purpose::STANDARD.encode(png))
}

fn table(out: &mut String, title: &str, rows: &[(String, String)]) {
    let _ = write!(out, "<div><h2>{}</h2><table class=\"kv\">", escape(title));
    for (k, v) in rows {
        let _ = write!(out, "<tr><th>{}</th><td>{}</td></tr>", escape(k), escape(v));
    }
    out.push_str("</table></div>");
}

/// A bar chart of `values` with `labels` under the bars (every `label_every`-th shown).
fn bars(out: &mut String, title: &str, labels: &[String], values: &[f64], unit: &str, label_every: usize) {
    let _ = write!(out, "<div><h2>{}</h2>", escape(title));
    if values.is_empty() {
        out.push_str("<p>none</p></div>");
        return;
    }
    let max = values.iter().copied().fold(0.0f64, f64::max).max(1e-12);
    let bw = (440.0 / values.len() as f64).clamp(2.0, 30.0);
    let (w, h) = (bw * values.len() as f64 + 60.0, 180.0);
    let _ =
        write!(out, "<svg class=\"chart\" width=\"{w:.0}\" height=\"{h:.0}\" viewBox=\"0 0 {w:.0} {h:.0}\">");
    let _ = write!(out, "<text x=\"0\" y=\"12\">{} {}</text>", fmt_num(max), escape(unit));
    for (i, &v) in values.iter().enumerate() {
        let bh = v / max * 130.0;
        let x = 50.0 + i as f64 * bw;
        let _ = write!(
            out,
            "<rect x=\"{x:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\"><title>{}: {} {}</title></rect>",
            150.0 - bh,
            (bw - 1.0).max(1.0),
            escape(&labels[i]),
            fmt_num(v),
            escape(unit)
        );
        if i % label_every.max(1) == 0 {
            let _ = write!(out, "<text x=\"{x:.1}\" y=\"166\">{}</text>", escape(&labels[i]));
        }
    }
    out.push_str("</svg></div>");
}

fn fmt_num(v: f64) -> String {
    if v >= 100.0 || v == v.round() {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

const STYLE: &str = "body{font:14px/1.4 system-ui,sans-serif;margin:20px;color:#222;max-width:1400px}\
h1{font-size:20px}h2{font-size:16px;margin-top:24px}table{border-collapse:collapse}\
td,th{padding:2px 10px 2px 0;text-align:left;vertical-align:top}th{font-weight:600}\
table.kv th{color:#555}.chart rect{fill:#3b6ea8}.chart text{font-size:10px;fill:#444}\
.views img{height:90px;image-rendering:pixelated;background:#000}.views td{border-top:1px solid #ddd}\
.warn{color:#a40}.grid{display:flex;flex-wrap:wrap;gap:0 40px;align-items:flex-start}code{background:#f3f3f3;padding:1px 4px}";

/// The report as one HTML page.
pub fn render(r: &RunReport) -> String {
    let mut out = String::new();
    let _ = write!(
        out,
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>cdsmvs report</title>\
         <style>{STYLE}</style></head><body><h1>cdsmvs run report</h1><p><code>{}</code></p>\
         <p>{} points written to <code>{}</code>, {} views, {} warning(s).</p>",
        escape(&r.command),
        r.points,
        escape(&r.output),
        r.views.len(),
        r.warnings.len()
    );
    out.push_str("<div class=\"grid\">");
    table(&mut out, "Scene", &r.scene);
    table(&mut out, "Models", &r.models);
    table(&mut out, "Options", &r.options);
    let rows: Vec<(String, String)> = r.parts.iter().map(|(k, v)| (k.clone(), format!("{v:.2} s"))).collect();
    table(&mut out, "Time per part", &rows);
    out.push_str("</div><div class=\"grid\">");

    let conf_labels: Vec<String> =
        (0..CONFIDENCE_BINS).map(|i| format!("{:.2}", i as f64 / CONFIDENCE_BINS as f64)).collect();
    let conf: Vec<f64> = r.confidence.iter().map(|&c| c as f64).collect();
    bars(&mut out, "Last-stage confidence of the valid pixels", &conf_labels, &conf, "pixels", 5);
    match &r.agreeing {
        Some(h) => {
            let labels: Vec<String> = (0..h.len()).map(|i| i.to_string()).collect();
            let values: Vec<f64> = h.iter().map(|&c| c as f64).collect();
            bars(
                &mut out,
                "Points by the other views that agreed",
                &labels,
                &values,
                "points",
                1.max(h.len() / 20),
            );
        }
        None => out.push_str(
            "<div><h2>Points by the other views that agreed</h2><p>not counted by this fusion</p></div>",
        ),
    }
    let names: Vec<String> = r.views.iter().map(|v| v.name.clone()).collect();
    let kept: Vec<f64> = r.views.iter().map(|v| v.points_kept.unwrap_or(0) as f64).collect();
    bars(&mut out, "Points kept per view", &names, &kept, "points", 1.max(names.len() / 25));

    out.push_str(
        "</div><h2>Views</h2><table class=\"views\"><tr><th>view</th><th>depth</th><th>last-stage confidence</th>\
         <th>size</th><th>valid pixels</th><th>points kept</th><th>time</th></tr>",
    );
    for v in &r.views {
        let conf = v
            .confidence_png
            .as_deref()
            .map_or("-".to_string(), |p| format!("<img alt=\"confidence\" src=\"{}\">", data_uri(p)));
        let time = match v.seconds {
            Some(s) => {
                let parts: Vec<String> = v.parts.iter().map(|(k, t)| format!("{k} {t:.2}")).collect();
                format!("{s:.2} s<br><small>{}</small>", escape(&parts.join(", ")))
            }
            None => "-".into(),
        };
        let pixels = (v.width * v.height).max(1);
        let _ = write!(
            out,
            "<tr><td>{}</td><td><img alt=\"depth\" src=\"{}\"></td><td>{conf}</td><td>{}x{}</td>\
             <td>{} ({:.1} %)</td><td>{}</td><td>{time}</td></tr>",
            escape(&v.name),
            data_uri(&v.depth_png),
            v.width,
            v.height,
            v.valid_pixels,
            100.0 * v.valid_pixels as f64 / pixels as f64,
            v.points_kept.map_or("-".into(), |k| k.to_string()),
        );
    }
    out.push_str("</table><h2>Warnings</h2>");
    if r.warnings.is_empty() {
        out.push_str("<p>none</p>");
    } else {
        out.push_str("<ul class=\"warn\">");
        for w in &r.warnings {
            let _ = write!(out, "<li>{}</li>", escape(w));
        }
        out.push_str("</ul>");
    }
    out.push_str("</body></html>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_is_self_contained_and_escaped() {
        let mut r = RunReport::new("cdsmvs-run <scene>".into());
        let depth = ndarray::Array2::from_elem((8, 8), 1.0f32);
        r.add_view("v&1", depth.view(), None).unwrap();
        r.warnings.push("skipping view <3>".into());
        let page = render(&r);
        assert!(page.contains("cdsmvs-run &lt;scene&gt;") && page.contains("v&amp;1"));
        assert!(page.contains("skipping view &lt;3&gt;"));
        assert!(page.contains("src=\"data:image/png;base64,iVBOR"), "inline PNG");
        for external in ["src=\"http", "href=", "<script src", "<link"] {
            assert!(!page.contains(external), "{external}");
        }
    }
}
