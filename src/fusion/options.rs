//! Fusion options. Each set validates itself; errors name the command-line option and the bad value.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Gipuma-style (fusibile) fusion, spec section 7.
///
/// `Default` is the published DTU evaluation setting: no probability threshold (`0,0,0`),
/// `disp_thresh` 0.1, `num_consistent` 2, no normal check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GipumaOptions {
    /// Per-stage confidence thresholds (`--prob-thresholds a,b,c`): a pixel keeps its depth when
    /// every stage's confidence is strictly above its threshold. Empty: no filter; one value:
    /// used for every stage; otherwise one value per confidence map of the views.
    pub prob_thresholds: Vec<f32>,
    /// Largest disparity difference, in pixels, `|f*b/d_proj - f*b/d_j|` (`--disp-thresh`).
    pub disp_thresh: f32,
    /// Number of other views that must agree for a point to be kept (`--num-consistent`).
    pub num_consistent: usize,
    /// Largest angle between the normals of agreeing pixels, in degrees (`--normal-thresh`);
    /// `None` switches the normal check off.
    pub normal_thresh_deg: Option<f32>,
}

impl Default for GipumaOptions {
    fn default() -> Self {
        Self::dtu()
    }
}

impl GipumaOptions {
    /// Published DTU setting (spec section 6): `0,0,0 / 0.1 / 2 / off`.
    pub fn dtu() -> Self {
        Self { prob_thresholds: vec![0.0; 3], disp_thresh: 0.1, num_consistent: 2, normal_thresh_deg: None }
    }

    /// A Tanks and Temples setting from the range of spec section 6 (0.8 per stage, 0.25, 4).
    pub fn tanks_and_temples() -> Self {
        Self { prob_thresholds: vec![0.8; 3], disp_thresh: 0.25, num_consistent: 4, normal_thresh_deg: None }
    }

    pub fn validate(&self) -> Result<()> {
        validate_prob_thresholds(&self.prob_thresholds)?;
        if !(self.disp_thresh.is_finite() && self.disp_thresh > 0.0) {
            return Err(invalid("--disp-thresh", self.disp_thresh, "must be a finite number of pixels > 0"));
        }
        if let Some(deg) = self.normal_thresh_deg {
            if !(deg.is_finite() && deg > 0.0 && deg <= 180.0) {
                return Err(invalid("--normal-thresh", deg, "must be an angle in degrees in (0, 180]"));
            }
        }
        Ok(())
    }
}

/// Consistency fusion (MVSNet / Vis-MVSNet style).
///
/// `Default`: no probability threshold (`0,0,0`), 3 agreeing source views, 1 pixel, 1 %.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConsistencyOptions {
    /// Per-stage confidence thresholds, the same rule as [`GipumaOptions::prob_thresholds`].
    pub prob_thresholds: Vec<f32>,
    /// Number of source views that must reproject a pixel consistently (`--min-views`).
    pub min_views: usize,
    /// Largest reprojection distance in reference pixels (`--reproj-px`).
    pub reproj_px: f32,
    /// Largest relative depth difference `|d_reproj - d| / d` (`--rel-depth`).
    pub rel_depth: f32,
}

impl Default for ConsistencyOptions {
    fn default() -> Self {
        Self { prob_thresholds: vec![0.0; 3], min_views: 3, reproj_px: 1.0, rel_depth: 0.01 }
    }
}

impl ConsistencyOptions {
    pub fn validate(&self) -> Result<()> {
        validate_prob_thresholds(&self.prob_thresholds)?;
        if !(self.reproj_px.is_finite() && self.reproj_px > 0.0) {
            return Err(invalid("--reproj-px", self.reproj_px, "must be a finite number of pixels > 0"));
        }
        if !(self.rel_depth.is_finite() && self.rel_depth > 0.0) {
            return Err(invalid("--rel-depth", self.rel_depth, "must be a finite relative difference > 0"));
        }
        Ok(())
    }
}

/// Which fusion to run, with its options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum FusionMethod {
    Gipuma(GipumaOptions),
    Consistency(ConsistencyOptions),
}

impl FusionMethod {
    /// The method's command-line name (`gipuma` or `consistency`).
    pub fn name(&self) -> &'static str {
        match self {
            FusionMethod::Gipuma(_) => "gipuma",
            FusionMethod::Consistency(_) => "consistency",
        }
    }

    /// The method of that command-line name with its default options.
    pub fn from_name(name: &str) -> Result<Self> {
        match name.trim().to_ascii_lowercase().as_str() {
            "gipuma" => Ok(FusionMethod::Gipuma(GipumaOptions::default())),
            "consistency" => Ok(FusionMethod::Consistency(ConsistencyOptions::default())),
            other => Err(Error::InvalidOption {
                name: "--fusion",
                value: other.to_string(),
                msg: "expected gipuma or consistency".into(),
            }),
        }
    }

    pub fn validate(&self) -> Result<()> {
        match self {
            FusionMethod::Gipuma(o) => o.validate(),
            FusionMethod::Consistency(o) => o.validate(),
        }
    }

    /// [`FusionMethod::validate`], and the per-stage thresholds checked against the `stages` the
    /// estimates will have (one value for every stage, or one per stage), before any depth map is
    /// computed.
    pub fn validate_for_stages(&self, stages: usize) -> Result<()> {
        self.validate()?;
        let t = match self {
            FusionMethod::Gipuma(o) => &o.prob_thresholds,
            FusionMethod::Consistency(o) => &o.prob_thresholds,
        };
        if t.len() > 1 && t.len() != stages {
            return Err(Error::InvalidOption {
                name: "--prob-thresholds",
                value: join(t),
                msg: format!(
                    "{} values for {stages} stages; give one value for every stage or one per stage (e.g. 0.5 or {})",
                    t.len(),
                    vec!["0.5"; stages].join(",")
                ),
            });
        }
        Ok(())
    }
}

/// Parse `--prob-thresholds`: comma-separated numbers (`0.8,0.8,0.8`, or one value for every
/// stage); an empty string means no filter. The result is validated.
pub fn parse_prob_thresholds(text: &str) -> Result<Vec<f32>> {
    let text = text.trim();
    if text.is_empty() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for field in text.split(',') {
        let field = field.trim();
        let v: f32 = field.parse().map_err(|_| Error::InvalidOption {
            name: "--prob-thresholds",
            value: text.to_string(),
            msg: format!("`{field}` is not a number; expected comma-separated values such as 0.8,0.8,0.8"),
        })?;
        out.push(v);
    }
    validate_prob_thresholds(&out)?;
    Ok(out)
}

fn validate_prob_thresholds(values: &[f32]) -> Result<()> {
    for (stage, &v) in values.iter().enumerate() {
        if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
            return Err(Error::InvalidOption {
                name: "--prob-thresholds",
                value: join(values),
                msg: format!("stage {} threshold {v} must be a probability in [0, 1]", stage + 1),
            });
        }
    }
    Ok(())
}

fn join(values: &[f32]) -> String {
    values.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(",")
}

fn invalid(name: &'static str, value: f32, msg: &str) -> Error {
    Error::InvalidOption { name, value: value.to_string(), msg: msg.to_string() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_dtu() {
        let o = GipumaOptions::default();
        assert_eq!(o.prob_thresholds, vec![0.0, 0.0, 0.0]);
        assert_eq!(o.disp_thresh, 0.1);
        assert_eq!(o.num_consistent, 2);
        assert_eq!(o.normal_thresh_deg, None);
        o.validate().unwrap();
        ConsistencyOptions::default().validate().unwrap();
        GipumaOptions::tanks_and_temples().validate().unwrap();
    }

    #[test]
    fn errors_name_option_and_value() {
        let o = GipumaOptions { disp_thresh: -0.5, ..Default::default() };
        let msg = o.validate().unwrap_err().to_string();
        assert!(msg.contains("--disp-thresh") && msg.contains("-0.5"), "{msg}");

        let o = GipumaOptions { normal_thresh_deg: Some(200.0), ..Default::default() };
        let msg = o.validate().unwrap_err().to_string();
        assert!(msg.contains("--normal-thresh") && msg.contains("200"), "{msg}");

        let o = GipumaOptions { prob_thresholds: vec![0.5, 1.5], ..Default::default() };
        let msg = o.validate().unwrap_err().to_string();
        assert!(msg.contains("--prob-thresholds") && msg.contains("1.5"), "{msg}");

        let o = ConsistencyOptions { reproj_px: f32::NAN, ..Default::default() };
        assert!(o.validate().unwrap_err().to_string().contains("--reproj-px"));
        let o = ConsistencyOptions { rel_depth: 0.0, ..Default::default() };
        assert!(o.validate().unwrap_err().to_string().contains("--rel-depth"));
    }

    #[test]
    fn parse_thresholds() {
        assert_eq!(parse_prob_thresholds("0.8, 0.7,0.6").unwrap(), vec![0.8, 0.7, 0.6]);
        assert_eq!(parse_prob_thresholds("0.5").unwrap(), vec![0.5]);
        assert!(parse_prob_thresholds("").unwrap().is_empty());
        let msg = parse_prob_thresholds("0.8,x").unwrap_err().to_string();
        assert!(msg.contains("`x`"), "{msg}");
        assert!(parse_prob_thresholds("0.8,-1").is_err());
    }

    #[test]
    fn thresholds_match_the_stages() {
        let with =
            |t: Vec<f32>| FusionMethod::Gipuma(GipumaOptions { prob_thresholds: t, ..Default::default() });
        for ok in [vec![], vec![0.5], vec![0.5, 0.5, 0.5]] {
            with(ok).validate_for_stages(3).unwrap();
        }
        let e = with(vec![0.5, 0.5]).validate_for_stages(3).unwrap_err().to_string();
        assert!(e.contains("--prob-thresholds") && e.contains("2 values for 3 stages"), "{e}");
        assert!(with(vec![0.5; 4]).validate_for_stages(3).is_err());
    }

    #[test]
    fn method_names() {
        assert_eq!(FusionMethod::from_name("Gipuma").unwrap().name(), "gipuma");
        assert_eq!(FusionMethod::from_name("consistency").unwrap().name(), "consistency");
        assert!(FusionMethod::from_name("colmap").is_err());
    }
}
