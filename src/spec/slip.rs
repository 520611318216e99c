//! The `slip:` section of the experiment spec: label detector, forest and scoring settings.

use serde::{Deserialize, Serialize};

/// Slip labelling, forest and scoring settings (STUDY §3, §7).
///
/// The CUSUM defaults were calibrated on the train split only ([`crate::slip::labels::calibrate`]
/// in `tests/slip_labels.rs`): over one- and two-sided detectors, k ∈ {0.1 .. 0.5} mm/frame,
/// h ∈ {1 .. 10} mm and reset level h/2, the setting whose pooled train slip fraction is
/// closest to the study's 10.5 % is one-sided, k = 0.3 mm/frame (about 2.6 × the median
/// frame-to-frame marker jitter of 0.115 mm, so jitter alone rarely accumulates), h = 1 mm,
/// reset at 0.5 mm: 10.3 % of train frames.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SlipSpec {
    /// Whether the runner trains slip forests and scores slip at all.
    pub enabled: bool,
    /// CUSUM drift k (metres per frame): changes of z smaller than this do not accumulate.
    pub drift_k: f64,
    /// CUSUM threshold h (metres): an alarm when the statistic exceeds it.
    pub threshold_h: f64,
    /// `one`: only increasing z (the object sliding away from the wrist camera); `two`: both.
    pub sided: Sided,
    /// How long a slip lasts after its alarm.
    pub duration: SlipDuration,
    /// Level (metres) the statistic must fall to for a slip to end (`until_reset`, `both`).
    pub reset_level: f64,
    /// Frames a slip lasts from its alarm (`min_frames`), or at least lasts (`both`).
    pub min_frames: usize,
    /// Forest input per frame: `frame_and_delta` (96 values) or `frame` (48).
    pub features: SlipFeatures,
    /// Slip horizons h to score: the forest classifies the predicted frame t+h.
    pub horizons: Vec<usize>,
    /// Random-forest settings.
    pub forest: ForestSpec,
    /// A grid of label settings to score the same trained cells under (a label-sensitivity
    /// study); absent: the settings above alone.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sweep: Option<SlipSweep>,
}

/// The label settings of a sweep: one grid, or a list of grids whose settings are taken in
/// order (a setting already listed is not repeated). Each setting is scored as its own study.
#[derive(Serialize, Clone, Debug, PartialEq)]
#[serde(untagged)]
pub enum SlipSweep {
    /// One grid.
    Grid(SlipGrid),
    /// Several grids, e.g. drift k × threshold h, then the reset level alone.
    Grids(Vec<SlipGrid>),
}

/// A list is [`SlipSweep::Grids`], anything else one [`SlipSweep::Grid`], so that a wrong key
/// is named with the keys a grid takes (an untagged enum would only say that nothing matched).
impl<'de> Deserialize<'de> for SlipSweep {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let value = serde_yaml_ng::Value::deserialize(deserializer)?;
        let sweep = if value.is_sequence() {
            serde_yaml_ng::from_value(value).map(SlipSweep::Grids)
        } else {
            serde_yaml_ng::from_value(value).map(SlipSweep::Grid)
        };
        sweep.map_err(serde::de::Error::custom)
    }
}

impl SlipSweep {
    /// The grids, in order.
    pub fn grids(&self) -> &[SlipGrid] {
        match self {
            SlipSweep::Grid(g) => std::slice::from_ref(g),
            SlipSweep::Grids(g) => g,
        }
    }
}

/// A grid of CUSUM label settings: every combination of the values listed (an axis left
/// empty keeps the spec's own value).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct SlipGrid {
    /// Values of the drift k (metres per frame).
    pub drift_k: Vec<f64>,
    /// Values of the threshold h (metres).
    pub threshold_h: Vec<f64>,
    /// Values of the reset level (metres).
    pub reset_level: Vec<f64>,
}

impl Default for SlipSpec {
    fn default() -> Self {
        SlipSpec {
            enabled: true,
            drift_k: 3e-4,
            threshold_h: 1e-3,
            sided: Sided::One,
            duration: SlipDuration::UntilReset,
            reset_level: 5e-4,
            min_frames: 0,
            features: SlipFeatures::FrameAndDelta,
            horizons: vec![10],
            forest: ForestSpec::default(),
            sweep: None,
        }
    }
}

/// Which direction of change in z the detector accumulates.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Sided {
    /// Increases of z only.
    One,
    /// Increases and decreases, each with its own sum; the statistic is the larger.
    Two,
}

/// The rule that ends a slip after its alarm.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SlipDuration {
    /// Until the statistic is back at or below `reset_level`.
    UntilReset,
    /// Exactly `min_frames` frames, then the sums restart at zero.
    MinFrames,
    /// At least `min_frames` frames and until the statistic is back at or below `reset_level`.
    Both,
}

/// Random-forest settings (the `biosphere` backend, see `results/forest_backends.md`).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ForestSpec {
    /// Number of trees.
    pub trees: usize,
    /// Maximum tree depth; `null` grows until leaves are pure or too small to split.
    pub max_depth: Option<usize>,
    /// Features tried at each split: `sqrt`, `all`, or a count.
    pub features_per_split: FeaturesPerSplit,
    /// A node with fewer samples is not split (at least 2).
    pub min_samples_split: usize,
    /// `none`, or `balanced`: slip and no-slip frames weigh equally in total.
    pub class_weight: ClassWeight,
    /// Seed of the bootstrap samples and feature draws.
    pub seed: u64,
}

impl Default for ForestSpec {
    fn default() -> Self {
        ForestSpec {
            trees: 100,
            max_depth: None,
            features_per_split: FeaturesPerSplit::Sqrt,
            min_samples_split: 2,
            class_weight: ClassWeight::None,
            seed: 42,
        }
    }
}

/// How many features a tree tries at each split.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(try_from = "FeaturesRepr", into = "FeaturesRepr")]
pub enum FeaturesPerSplit {
    /// floor(√d), at least 1.
    Sqrt,
    /// All d features.
    All,
    /// This many (at most d).
    Count(usize),
}

/// The YAML form of [`FeaturesPerSplit`]: a name or a number.
#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum FeaturesRepr {
    Name(String),
    Count(usize),
}

impl TryFrom<FeaturesRepr> for FeaturesPerSplit {
    type Error = String;
    fn try_from(r: FeaturesRepr) -> Result<Self, String> {
        match r {
            FeaturesRepr::Name(n) if n == "sqrt" => Ok(FeaturesPerSplit::Sqrt),
            FeaturesRepr::Name(n) if n == "all" => Ok(FeaturesPerSplit::All),
            FeaturesRepr::Name(n) => Err(format!("features_per_split: expected sqrt, all or a count, got {n:?}")),
            FeaturesRepr::Count(c) => Ok(FeaturesPerSplit::Count(c)),
        }
    }
}

impl From<FeaturesPerSplit> for FeaturesRepr {
    fn from(f: FeaturesPerSplit) -> Self {
        match f {
            FeaturesPerSplit::Sqrt => FeaturesRepr::Name("sqrt".into()),
            FeaturesPerSplit::All => FeaturesRepr::Name("all".into()),
            FeaturesPerSplit::Count(c) => FeaturesRepr::Count(c),
        }
    }
}

/// Class weighting of the forest's training samples.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ClassWeight {
    /// Every sample weighs 1.
    None,
    /// The minority class is replicated so both classes weigh about equally.
    Balanced,
}

impl SlipSpec {
    /// The settings of the sweep, in order (grid by grid; in a grid drift k, then threshold
    /// h, then reset level varying fastest; a setting listed before is left out), each
    /// without a sweep; just these settings without one.
    pub fn sweep_settings(&self) -> Vec<SlipSpec> {
        let one = SlipSpec { sweep: None, ..self.clone() };
        let Some(sweep) = &self.sweep else { return vec![one] };
        let axis = |values: &[f64], own: f64| if values.is_empty() { vec![own] } else { values.to_vec() };
        let mut out: Vec<SlipSpec> = Vec::new();
        for grid in sweep.grids() {
            for &drift_k in &axis(&grid.drift_k, self.drift_k) {
                for &threshold_h in &axis(&grid.threshold_h, self.threshold_h) {
                    for &reset_level in &axis(&grid.reset_level, self.reset_level) {
                        let s = SlipSpec { drift_k, threshold_h, reset_level, ..one.clone() };
                        if !out.contains(&s) {
                            out.push(s);
                        }
                    }
                }
            }
        }
        out
    }

    /// A name for these label settings, in millimetres: `k0.30-h1.00-r0.50` (drift k,
    /// threshold h, reset level).
    pub fn label(&self) -> String {
        format!("k{:.2}-h{:.2}-r{:.2}", self.drift_k * 1e3, self.threshold_h * 1e3, self.reset_level * 1e3)
    }

    /// Every problem with these settings, each prefixed with `path` (e.g. `slip`).
    pub fn validate(&self, path: &str) -> Vec<String> {
        let mut errors = Vec::new();
        if let Some(sweep) = &self.sweep {
            for (i, g) in sweep.grids().iter().enumerate() {
                if g.drift_k.is_empty() && g.threshold_h.is_empty() && g.reset_level.is_empty() {
                    let at = if matches!(sweep, SlipSweep::Grids(_)) {
                        format!("{path}.sweep[{i}]")
                    } else {
                        format!("{path}.sweep")
                    };
                    errors.push(format!("{at}: must list values of drift_k, threshold_h or reset_level"));
                }
            }
            if sweep.grids().is_empty() {
                errors.push(format!("{path}.sweep: must list at least one grid"));
            }
            if !self.enabled {
                errors.push(format!("{path}.sweep: needs slip prediction on (enabled: true)"));
            }
            let settings = self.sweep_settings();
            let mut labels = std::collections::BTreeSet::new();
            for (i, s) in settings.iter().enumerate() {
                for e in s.validate(&format!("{path}.sweep (setting {} of {}, {})", i + 1, settings.len(), s.label())) {
                    errors.push(e);
                }
                if !labels.insert(s.label()) {
                    errors.push(format!(
                        "{path}.sweep: two settings share the name {} (values closer than 0.01 mm)",
                        s.label()
                    ));
                }
            }
        }
        let mut positive = |name: &str, v: f64, strict: bool| {
            let bad = !v.is_finite() || if strict { v <= 0.0 } else { v < 0.0 };
            if bad {
                let want = if strict { "> 0" } else { ">= 0" };
                errors.push(format!("{path}.{name}: must be {want}, got {v}"));
            }
        };
        positive("drift_k", self.drift_k, false);
        positive("threshold_h", self.threshold_h, true);
        positive("reset_level", self.reset_level, false);
        if self.duration != SlipDuration::MinFrames && self.reset_level >= self.threshold_h {
            errors.push(format!(
                "{path}.reset_level: must be below threshold_h ({}), got {}",
                self.threshold_h, self.reset_level
            ));
        }
        if self.duration != SlipDuration::UntilReset && self.min_frames == 0 {
            let rule = if self.duration == SlipDuration::MinFrames { "min_frames" } else { "both" };
            errors.push(format!("{path}.min_frames: must be >= 1 with duration {rule}, got 0"));
        }
        if self.horizons.is_empty() {
            errors.push(format!("{path}.horizons: must list at least one horizon"));
        }
        for (i, h) in self.horizons.iter().enumerate() {
            if *h == 0 {
                errors.push(format!("{path}.horizons[{i}]: must be >= 1, got 0"));
            }
        }
        let f = &self.forest;
        if f.trees == 0 {
            errors.push(format!("{path}.forest.trees: must be >= 1, got 0"));
        }
        if f.max_depth == Some(0) {
            errors.push(format!("{path}.forest.max_depth: must be >= 1 or null, got 0"));
        }
        if f.min_samples_split < 2 {
            errors.push(format!("{path}.forest.min_samples_split: must be >= 2, got {}", f.min_samples_split));
        }
        if f.features_per_split == FeaturesPerSplit::Count(0) {
            errors.push(format!("{path}.forest.features_per_split: must be >= 1, got 0"));
        }
        errors
    }
}

/// Which values describe a frame for the forest.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SlipFeatures {
    /// The frame and its change from the previous frame (96 values).
    FrameAndDelta,
    /// The frame alone (48 values).
    Frame,
}
