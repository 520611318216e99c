//! The one place that names concrete models: spec names → constructors.

use super::model::{Conventions, Model, ModelConfig};
use crate::spec::{not_registered_reason, residual_option, STUDY_MODELS};

/// Builds a model for one cell of a study.
pub type Constructor = Box<dyn Fn(&ModelConfig) -> anyhow::Result<Box<dyn Model>> + Send + Sync>;

/// Spec names mapped to constructors, in registration order.
pub struct Registry {
    entries: Vec<(String, Constructor)>,
}

impl Registry {
    /// An empty registry (add models with [`Registry::register`]).
    pub fn empty() -> Self {
        Registry { entries: Vec::new() }
    }

    /// The models built into tactile-bench.
    pub fn builtin() -> Self {
        let mut r = Registry::empty();
        r.register("persistence", |cfg| Ok(Box::new(super::persistence::Persistence::new(cfg)?)));
        r.register("drift", |cfg| Ok(Box::new(super::drift::Drift::new(cfg)?)));
        r.register("ridge", |cfg| Ok(Box::new(super::ridge::Ridge::new(cfg)?)));
        r.register("mlp", |cfg| Ok(Box::new(super::mlp::Mlp::new(cfg)?)));
        r.register("mlp_ac", |cfg| Ok(Box::new(super::mlp_ac::MlpAc::new(cfg)?)));
        r.register("actp", |cfg| Ok(Box::new(super::actp::Actp::new(cfg)?)));
        r.register("actvp", |cfg| Ok(Box::new(super::actvp::Actvp::new(cfg)?)));
        r.register("cdna", |cfg| Ok(Box::new(super::cdna::Cdna::new(cfg)?)));
        for variant in [super::pmn::PmnVariant::Pmn, super::pmn::PmnVariant::PmnAc, super::pmn::PmnVariant::PmnAcNa] {
            r.register(variant.name(), move |cfg| Ok(Box::new(super::pmn::Pmn::new(cfg, variant)?)));
        }
        r.register("svg", |cfg| Ok(Box::new(super::svg::Svg::new(cfg)?)));
        r
    }

    /// Adds (or replaces) a model under `name`.
    pub fn register<F>(&mut self, name: &str, build: F) -> &mut Self
    where
        F: Fn(&ModelConfig) -> anyhow::Result<Box<dyn Model>> + Send + Sync + 'static,
    {
        match self.entries.iter_mut().find(|(n, _)| n == name) {
            Some(entry) => entry.1 = Box::new(build),
            None => self.entries.push((name.to_string(), Box::new(build))),
        }
        self
    }

    /// Whether `name` is registered.
    pub fn contains(&self, name: &str) -> bool {
        self.entries.iter().any(|(n, _)| n == name)
    }

    /// Why a study model ([`STUDY_MODELS`]) is missing from this registry, if `name` is one.
    pub fn planned_reason(&self, name: &str) -> Option<&'static str> {
        not_registered_reason(name, &self.names())
    }

    /// Study models this registry lacks, with the reason.
    pub fn planned(&self) -> impl Iterator<Item = (&str, &str)> {
        STUDY_MODELS.into_iter().filter_map(|n| self.planned_reason(n).map(|r| (n, r)))
    }

    /// Registered names, in registration order.
    pub fn names(&self) -> Vec<&str> {
        self.entries.iter().map(|(n, _)| n.as_str()).collect()
    }

    /// Builds the model registered as `name`. The option `residual` (`true` or `false`,
    /// default `false`) is the harness's, taken out of the options the constructor sees:
    /// `true` wraps a model with trainable variables so that it predicts the change from the
    /// last context frame (`src/models/residual.rs`); a model without them is an error.
    /// Under `conventions: authors` an image model the authors fed mirrored images
    /// ([`Model::authors_images_mirrored`]) is wrapped to see them so
    /// (`src/models/mirrored.rs`); such a model cannot be residual.
    pub fn build(&self, name: &str, cfg: &ModelConfig) -> anyhow::Result<Box<dyn Model>> {
        let (_, build) = self.entries.iter().find(|(n, _)| n == name).ok_or_else(|| {
            anyhow::anyhow!("model {name:?} is not registered; registered: {}", self.names().join(", "))
        })?;
        let (residual, options) = residual_option(name, &cfg.options)?;
        anyhow::ensure!(
            !(residual && cfg.conventions == Conventions::Authors),
            "model {name}: conventions: authors: the authors' models are not residual; drop options.residual"
        );
        let model = build(&ModelConfig { options, ..cfg.clone() })?;
        anyhow::ensure!(
            model.info().name == name,
            "model registered as {name:?} calls itself {:?} in its info(): the two names must be the same \
             (records, tables and specs name a model by it)",
            model.info().name
        );
        if cfg.conventions == Conventions::Authors && model.authors_images_mirrored() {
            return Ok(Box::new(super::mirrored::AuthorsImages::new(model)));
        }
        if !residual {
            return Ok(model);
        }
        Ok(Box::new(super::residual::Residual::new(model)?))
    }
}
