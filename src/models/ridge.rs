//! Ridge: closed-form ridge regression from a window's context and planned motion to the
//! horizon's changes from the last context frame (darts' `LinearRegressionModel`, with the
//! poses as covariates). Action-conditioned; fitted, not trained: no epochs.
//!
//! Features per window (d = 48·c + (h+1)·P + 1): the last context frame x_{c-1}, the context's
//! frame-to-frame changes x_i − x_{i−1} (i = 1 .. c−1), the poses p_{c−1} .. p_{c+h−1} (the
//! current pose and the h planned ones) and a constant 1. Targets: x_{c+j} − x_{c−1} for
//! j = 0 .. h−1 (h·48 values). On the n train windows the fit solves, for each λ of the
//! option `lambdas`, (XᵀX/n + λ·D) W = XᵀY/n with D the identity except for the constant's
//! entry (the intercept is not penalised): sums in f64 in window order, a Cholesky solve in
//! f64. The λ with the lowest validation loss (the cell's loss over the validation windows,
//! the loss of the train windows when there are none; the first of equal ones) is kept.
//! Prediction: x_{c−1} + (features · W) per horizon step. Before fitting W = 0: persistence.

use super::model::{
    parse_options, ClosedFormFit, Features, FitWindows, Model, ModelConfig, ModelInfo, TrainingDefaults,
};
use crate::data::TACTILE_DIM;
use crate::data::{Batch, Representation};
use crate::nn::Mode;
use crate::spec::LossKind;
use candle_core::{DType, Result, Tensor, Var};
use candle_nn::VarMap;
use serde::Deserialize;
use std::time::Instant;

/// The default λ grid: 10⁻⁸ .. 10⁰.
const LAMBDAS: [f64; 9] = [1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0];

/// Options of `ridge`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RidgeOptions {
    /// The λ values tried (each > 0); default 10⁻⁸ .. 10⁰ by decades.
    #[serde(default)]
    lambdas: Option<Vec<f64>>,
}

/// The ridge baseline.
pub struct Ridge {
    info: ModelInfo,
    lambdas: Vec<f64>,
    features: usize,
    horizon: usize,
    weight: Var,
    fitted: VarMap,
}

impl Ridge {
    /// Builds the (unfitted) model for `cfg.context`, `cfg.horizon` and `cfg.pose_dim`.
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        let o: RidgeOptions = parse_options(cfg, "ridge")?;
        let lambdas = o.lambdas.unwrap_or_else(|| LAMBDAS.to_vec());
        anyhow::ensure!(
            !lambdas.is_empty() && lambdas.iter().all(|l| l.is_finite() && *l > 0.0),
            "options of model ridge: lambdas: must list at least one finite value > 0, got {lambdas:?}"
        );
        anyhow::ensure!(cfg.context >= 1 && cfg.horizon >= 1, "ridge needs at least one context and one horizon frame");
        let features = feature_count(cfg.context, cfg.horizon, cfg.pose_dim);
        let fitted = VarMap::new();
        let out = cfg.horizon * TACTILE_DIM;
        fitted.get((features, out), "weight", candle_nn::Init::Const(0.0), DType::F32, &cfg.device)?;
        let weight = fitted.data().lock().expect("varmap lock").get("weight").expect("the weight just made").clone();
        let info = ModelInfo {
            name: "ridge".into(),
            display_name: "Ridge".into(),
            representation: Representation::Taxels,
            features: Features { action_conditioned: true, linear: true, ..Features::default() },
            parameters: features * out,
            extends_horizon: false,
            training: TrainingDefaults { loss: LossKind::Mse, epochs: 0, ..TrainingDefaults::default() },
            residual: false,
        };
        Ok(Ridge { info, lambdas, features, horizon: cfg.horizon, weight, fitted })
    }

    /// Sets W from the f64 solution (row-major `[d, h·48]`).
    fn set_weight(&self, w: &[f64]) -> Result<()> {
        let values: Vec<f32> = w.iter().map(|&v| v as f32).collect();
        let t = Tensor::from_vec(values, (self.features, self.horizon * TACTILE_DIM), self.weight.device())?;
        self.weight.set(&t)
    }

    /// Features and targets of a batch, row-major f64: `[B, d]` and `[B, h·48]`.
    fn design(&self, batch: &Batch) -> Result<(Vec<f64>, Vec<f64>, usize)> {
        let x = features(batch)?;
        let last = batch.frames.narrow(1, batch.context - 1, 1)?;
        let y = batch.target()?.broadcast_sub(&last)?.flatten_from(1)?;
        let to_f64 = |t: &Tensor| -> Result<Vec<f64>> { t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>() };
        Ok((to_f64(&x)?, to_f64(&y)?, batch.len()))
    }

    /// The mean loss `kind` of the current W over `windows`.
    fn loss_over(&self, w: &FitWindows, windows: &[crate::data::WindowRef]) -> Result<f64> {
        let (mut sum, mut n) = (0.0f64, 0usize);
        for chunk in windows.chunks(w.batch_size.max(1)) {
            let batch = (w.make_batch)(chunk)?;
            let pred = self.forward(&batch, Mode::Eval)?;
            let loss = crate::nn::loss::horizon_loss(w.loss, &pred, &batch.target()?)?.to_scalar::<f32>()?;
            sum += loss as f64 * chunk.len() as f64;
            n += chunk.len();
        }
        Ok(sum / n.max(1) as f64)
    }

    fn fit(&self, w: &FitWindows) -> anyhow::Result<ClosedFormFit> {
        anyhow::ensure!(!w.train.is_empty(), "no train windows to fit ridge");
        let t0 = Instant::now();
        let (d, q) = (self.features, self.horizon * TACTILE_DIM);
        // Upper triangle of XᵀX and all of XᵀY, summed in window order.
        let (mut gram, mut cross) = (vec![0f64; d * d], vec![0f64; d * q]);
        for chunk in w.train.chunks(w.batch_size.max(1)) {
            let (x, y, b) = self.design(&(w.make_batch)(chunk)?)?;
            for r in 0..b {
                let (xr, yr) = (&x[r * d..(r + 1) * d], &y[r * q..(r + 1) * q]);
                for i in 0..d {
                    let xi = xr[i];
                    if xi == 0.0 {
                        continue;
                    }
                    for (g, &xj) in gram[i * d + i..(i + 1) * d].iter_mut().zip(&xr[i..]) {
                        *g += xi * xj;
                    }
                    for (c, &yj) in cross[i * q..(i + 1) * q].iter_mut().zip(yr) {
                        *c += xi * yj;
                    }
                }
            }
        }
        let n = w.train.len() as f64;
        for i in 0..d {
            for j in 0..i {
                gram[i * d + j] = gram[j * d + i];
            }
        }
        gram.iter_mut().for_each(|g| *g /= n);
        cross.iter_mut().for_each(|c| *c /= n);
        let select_on = if w.val.is_empty() { w.train } else { w.val };
        let mut scores = Vec::with_capacity(self.lambdas.len());
        let mut best: Option<(usize, f64, Vec<f64>)> = None;
        for (k, &lambda) in self.lambdas.iter().enumerate() {
            let mut a = gram.clone();
            for i in 0..d - 1 {
                a[i * d + i] += lambda;
            }
            let Some(solution) = solve_spd(&mut a, &cross, d, q) else {
                scores.push(serde_json::Value::Null);
                continue;
            };
            self.set_weight(&solution)?;
            let loss = self.loss_over(w, select_on)?;
            scores.push(loss.into());
            if loss.is_finite() && best.as_ref().is_none_or(|b| loss < b.1) {
                best = Some((k, loss, solution));
            }
        }
        let (k, loss, solution) =
            best.ok_or_else(|| anyhow::anyhow!("ridge: no λ of {:?} gave a finite fit", self.lambdas))?;
        self.set_weight(&solution)?;
        let details = serde_json::json!({
            "lambda": self.lambdas[k],
            "lambdas": self.lambdas,
            "selected_on": if w.val.is_empty() { "train windows (no validation windows)" } else { "validation windows" },
            "selection_loss": format!("{:?}", w.loss).to_lowercase(),
            "losses": scores,
            "best_loss": loss,
            "train_windows": w.train.len(),
            "val_windows": w.val.len(),
            "features": d,
            "wall_s": t0.elapsed().as_secs_f64(),
        });
        let serde_json::Value::Object(details) = details else { unreachable!("a JSON object literal") };
        Ok(ClosedFormFit { method: "closed-form ridge regression".into(), details })
    }
}

/// Features per window for context c, horizon h and P pose values.
fn feature_count(c: usize, h: usize, p: usize) -> usize {
    c * TACTILE_DIM + (h + 1) * p + 1
}

/// The features of every window of `batch`: `[B, d]` (module doc).
fn features(batch: &Batch) -> Result<Tensor> {
    let (c, h, b) = (batch.context, batch.horizon, batch.len());
    let context = batch.context_frames()?;
    let mut parts = vec![context.narrow(1, c - 1, 1)?.flatten_from(1)?];
    if c > 1 {
        let deltas = (context.narrow(1, 1, c - 1)? - context.narrow(1, 0, c - 1)?)?;
        parts.push(deltas.flatten_from(1)?);
    }
    parts.push(batch.poses.narrow(1, c - 1, h + 1)?.flatten_from(1)?);
    parts.push(Tensor::ones((b, 1), batch.frames.dtype(), batch.frames.device())?);
    Tensor::cat(&parts, 1)
}

/// Solves A·X = B for symmetric positive definite `a` (`[d, d]`, overwritten by its Cholesky
/// factor) and `b` (`[d, q]`); `None` when A is not positive definite in f64.
fn solve_spd(a: &mut [f64], b: &[f64], d: usize, q: usize) -> Option<Vec<f64>> {
    for j in 0..d {
        let mut s = a[j * d + j];
        for k in 0..j {
            s -= a[j * d + k] * a[j * d + k];
        }
        if s <= 0.0 || !s.is_finite() {
            return None;
        }
        let l = s.sqrt();
        a[j * d + j] = l;
        for i in j + 1..d {
            let mut s = a[i * d + j];
            for k in 0..j {
                s -= a[i * d + k] * a[j * d + k];
            }
            a[i * d + j] = s / l;
        }
    }
    // L·Z = B, then Lᵀ·X = Z, row by row over all q columns.
    let mut x = b.to_vec();
    for i in 0..d {
        for k in 0..i {
            let l = a[i * d + k];
            if l != 0.0 {
                let (done, rest) = x.split_at_mut(i * q);
                for (xi, &xk) in rest[..q].iter_mut().zip(&done[k * q..(k + 1) * q]) {
                    *xi -= l * xk;
                }
            }
        }
        let l = a[i * d + i];
        x[i * q..(i + 1) * q].iter_mut().for_each(|v| *v /= l);
    }
    for i in (0..d).rev() {
        for k in i + 1..d {
            let l = a[k * d + i];
            if l != 0.0 {
                let (head, tail) = x.split_at_mut(k * q);
                for (xi, &xk) in head[i * q..(i + 1) * q].iter_mut().zip(&tail[..q]) {
                    *xi -= l * xk;
                }
            }
        }
        let l = a[i * d + i];
        x[i * q..(i + 1) * q].iter_mut().for_each(|v| *v /= l);
    }
    Some(x)
}

impl Model for Ridge {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, _mode: Mode) -> Result<Tensor> {
        let (b, h) = (batch.len(), self.horizon);
        if batch.horizon != h {
            candle_core::bail!("ridge was built for horizon {h}, the batch has {}", batch.horizon);
        }
        let change = features(batch)?.matmul(self.weight.as_tensor())?.reshape((b, h, TACTILE_DIM))?;
        change.broadcast_add(&batch.frames.narrow(1, batch.context - 1, 1)?)
    }

    fn fit_closed_form(&self, windows: &FitWindows) -> Option<anyhow::Result<ClosedFormFit>> {
        Some(self.fit(windows))
    }

    fn fitted_vars(&self) -> Option<&VarMap> {
        Some(&self.fitted)
    }
}
