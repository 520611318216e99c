//! The one place that names concrete models: spec names → constructors.

use super::{Model, ModelConfig};

/// Builds a model for one cell of a study.
pub type Constructor = Box<dyn Fn(&ModelConfig) -> anyhow::Result<Box<dyn Model>> + Send + Sync>;

/// Spec names mapped to constructors, in registration order.
pub struct Registry {
    entries: Vec<(String, Constructor)>,
    planned: Vec<(String, String)>,
}

impl Registry {
    /// An empty registry (add models with [`Registry::register`]).
    pub fn empty() -> Self {
        Registry { entries: Vec::new(), planned: Vec::new() }
    }

    /// The models built into tactile-bench.
    pub fn builtin() -> Self {
        let mut r = Registry::empty();
        r.register("persistence", |cfg| Ok(Box::new(super::persistence::Persistence::new(cfg))));
        r.register("mlp", |cfg| Ok(Box::new(super::mlp::Mlp::new(cfg)?)));
        r.register("mlp_ac", |cfg| Ok(Box::new(super::mlp_ac::MlpAc::new(cfg)?)));
        r.register("actp", |cfg| Ok(Box::new(super::actp::Actp::new(cfg)?)));
        r.register("actvp", |cfg| Ok(Box::new(super::actvp::Actvp::new(cfg)?)));
        r.register("cdna", |cfg| Ok(Box::new(super::cdna::Cdna::new(cfg)?)));
        for variant in [super::pmn::PmnVariant::Pmn, super::pmn::PmnVariant::PmnAc, super::pmn::PmnVariant::PmnAcNa] {
            r.register(variant.name(), move |cfg| Ok(Box::new(super::pmn::Pmn::new(cfg, variant)?)));
        }
        r.register("svg", |cfg| Ok(Box::new(super::svg::Svg::new(cfg)?)));
        for name in ["mlp", "mlp_ac", "actp", "actvp", "pmn", "pmn_ac", "pmn_ac_na", "svg", "cdna"] {
            r.plan(name, "a model of the study not yet implemented in tactile-bench");
        }
        r
    }

    /// Adds (or replaces) a model under `name`.
    pub fn register<F>(&mut self, name: &str, build: F) -> &mut Self
    where
        F: Fn(&ModelConfig) -> anyhow::Result<Box<dyn Model>> + Send + Sync + 'static,
    {
        self.planned.retain(|(n, _)| n != name);
        match self.entries.iter_mut().find(|(n, _)| n == name) {
            Some(entry) => entry.1 = Box::new(build),
            None => self.entries.push((name.to_string(), Box::new(build))),
        }
        self
    }

    /// Records a study model that this build does not provide, with the reason.
    fn plan(&mut self, name: &str, reason: &str) {
        if !self.contains(name) {
            self.planned.push((name.to_string(), reason.to_string()));
        }
    }

    /// Whether `name` is registered.
    pub fn contains(&self, name: &str) -> bool {
        self.entries.iter().any(|(n, _)| n == name)
    }

    /// Why a known study model is missing from this build, if it is one.
    pub fn planned_reason(&self, name: &str) -> Option<&str> {
        self.planned.iter().find(|(n, _)| n == name).map(|(_, r)| r.as_str())
    }

    /// Study models this build lacks, with the reason.
    pub fn planned(&self) -> impl Iterator<Item = (&str, &str)> {
        self.planned.iter().map(|(n, r)| (n.as_str(), r.as_str()))
    }

    /// Registered names, in registration order.
    pub fn names(&self) -> Vec<&str> {
        self.entries.iter().map(|(n, _)| n.as_str()).collect()
    }

    /// Builds the model registered as `name`.
    pub fn build(&self, name: &str, cfg: &ModelConfig) -> anyhow::Result<Box<dyn Model>> {
        let (_, build) = self
            .entries
            .iter()
            .find(|(n, _)| n == name)
            .ok_or_else(|| anyhow::anyhow!("model {name:?} is not registered; registered: {}", self.names().join(", ")))?;
        build(cfg)
    }
}
