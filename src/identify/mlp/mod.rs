//! The paper's "BP neural network" baseline: a multilayer perceptron trained by backpropagation.
//!
//! # Network
//!
//! A fully connected feed-forward network maps the standardised state
//! `x = [q, qd, qdd]` (`3n` inputs for `n` joints) to the standardised joint torques (`n`
//! outputs):
//!
//! ```text
//! a_0 = x,   a_l = tanh(W_l a_{l-1} + b_l)  (hidden layers),   y = W_L a_{L-1} + b_L  (linear)
//! ```
//!
//! The hidden widths are [`MlpSettings::hidden`] (at most [`MAX_WIDTH`] each), the activation is
//! [`Activation::Tanh`]. Weights start from the Glorot/Xavier uniform distribution
//! `U(-sqrt(6 / (fan_in + fan_out)), +...)`, biases at zero.
//!
//! # Normalisation
//!
//! Every input column and every joint torque is standardised with the *training* set's mean and
//! (population) standard deviation; a constant column keeps a scale of 1. The statistics are part
//! of the model, so [`MlpModel`] takes and returns physical units (rad, rad/s, rad/s^2, N*m).
//!
//! # Training
//!
//! The loss is the mean squared error of the standardised torques over a minibatch
//! (`1 / (B n) sum (y^ - y)^2`). Gradients come from hand-written backpropagation on batched
//! `DMatrix` products (one column per sample), in `f64`. Parameters are updated by Adam with
//! bias correction; [`MlpSettings::weight_decay`] is applied decoupled from the gradient (AdamW
//! style, weights only, not biases). Every epoch visits the training set once in minibatches of
//! [`MlpSettings::batch_size`] (the last one may be smaller), reshuffled per epoch.
//!
//! After every epoch the validation RMSE (N*m, pooled over joints, as [`super::Errors::rmse`]) is
//! computed; the weights with the lowest validation RMSE are kept and returned (early stopping),
//! and training stops after [`MlpSettings::patience`] epochs without improvement, after
//! [`MlpSettings::epochs`] epochs, or when [`MlpSettings::time_budget`] has elapsed (checked after
//! every minibatch; the interrupted epoch is still validated). The observer passed to [`fit`] sees
//! every epoch; if it returns [`ControlFlow::Break`], [`fit`] returns
//! [`IdentifyError::Cancelled`] and no model (use the time budget or the patience to stop early
//! *with* a model).
//!
//! # Determinism
//!
//! One `ChaCha8Rng` seeded with [`MlpSettings::seed`] draws the initial weights and then the
//! per-epoch shuffles. All reductions run sequentially in a fixed order (no threads), so the same
//! data, settings and seed give bit-identical weights on the same machine and build, unless the
//! time budget ends training (then the epoch count depends on the machine's speed).
//!
//! # Prediction
//!
//! [`MlpModel`] implements [`InverseDynamics`] without allocating: the layer activations live in
//! two stack buffers of [`MAX_WIDTH`] values, which is why every layer width (including `3n`) is
//! capped and validated. [`MlpModel::predict_batch`] evaluates many states with matrix products;
//! both agree to round-off (the summation order differs).

use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use nalgebra::{DMatrix, DVector};
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{IdentifyError, Samples};
use crate::dynamics::InverseDynamics;

mod model;

pub use model::{MlpModel, MlpParams};

/// Largest width of any layer, inputs (`3n`) and outputs included: the size of the stack
/// buffers of [`MlpModel::inverse_dynamics`](InverseDynamics::inverse_dynamics).
pub const MAX_WIDTH: usize = 512;

/// States per chunk in batched prediction (bounds the temporary matrices).
const PREDICT_CHUNK: usize = 1024;

/// Activation of the hidden layers (the output layer is linear).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// Hyperbolic tangent.
    #[default]
    Tanh,
}

impl Activation {
    fn apply(self, z: f64) -> f64 {
        match self {
            Self::Tanh => z.tanh(),
        }
    }

    /// The derivative expressed through the activation's output `a`.
    fn derivative_from_output(self, a: f64) -> f64 {
        match self {
            Self::Tanh => 1.0 - a * a,
        }
    }
}

/// Network shape, optimiser and stopping rules.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpSettings {
    /// Widths of the hidden layers (at least one layer, each `1..=MAX_WIDTH`).
    pub hidden: Vec<usize>,
    /// Activation of the hidden layers.
    pub activation: Activation,
    /// Adam step size.
    pub learning_rate: f64,
    /// Adam decay of the first moment, in `[0, 1)`.
    pub beta1: f64,
    /// Adam decay of the second moment, in `[0, 1)`.
    pub beta2: f64,
    /// Adam denominator guard, > 0.
    pub epsilon: f64,
    /// Maximum number of passes over the training set.
    pub epochs: usize,
    /// Samples per minibatch.
    pub batch_size: usize,
    /// Decoupled weight decay per step (AdamW: `w -= learning_rate * weight_decay * w`), >= 0.
    pub weight_decay: f64,
    /// Seed of the initial weights and of the minibatch shuffles.
    pub seed: u64,
    /// Stop after this many epochs without a better validation RMSE (`None` or 0: run all
    /// epochs, as a patience of 0 means for the RBF methods). The best-validation weights are
    /// returned either way.
    pub patience: Option<usize>,
    /// Stop once this much wall time has elapsed (`None`: no limit).
    pub time_budget: Option<Duration>,
}

impl Default for MlpSettings {
    fn default() -> Self {
        Self::default_preset()
    }
}

impl MlpSettings {
    /// Two hidden layers of 64, Adam at 1e-3, minibatches of 64, no weight decay, at most 1000
    /// epochs with a patience of 200: about 10 s for 1600 samples of a six-joint robot on one core.
    pub fn default_preset() -> Self {
        Self {
            hidden: vec![64, 64],
            activation: Activation::Tanh,
            learning_rate: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            epochs: 1000,
            batch_size: 64,
            weight_decay: 0.0,
            seed: 0,
            patience: Some(200),
            time_budget: None,
        }
    }

    /// A larger budget for the Table 2 comparison: the same network with weight decay 0.1, up to
    /// 5000 epochs with a patience of 1000, at most 10 minutes.
    ///
    /// On the paper's 2000 noise-free samples of the reference robot (split 0.8 / 0.1 / 0.1),
    /// weight decay 0.1 lowered the test RMSE from 0.145 (default preset) to 0.124 of the torque
    /// standard deviation; wider (128, 128) or deeper (64, 64, 64) networks fitted the training
    /// set better but generalised worse.
    pub fn paper_preset() -> Self {
        Self {
            weight_decay: 0.1,
            epochs: 5000,
            patience: Some(1000),
            time_budget: Some(Duration::from_secs(600)),
            ..Self::default_preset()
        }
    }

    /// Checks every setting; the error names the first bad one.
    pub fn validate(&self) -> Result<(), IdentifyError> {
        let bad = |name: &str, reason: String| {
            Err(IdentifyError::InvalidSetting {
                name: name.to_string(),
                reason,
            })
        };
        if self.hidden.is_empty() {
            return bad("hidden", "at least one hidden layer is needed".into());
        }
        if let Some(w) = self.hidden.iter().find(|w| **w == 0 || **w > MAX_WIDTH) {
            return bad(
                "hidden",
                format!("layer width {w} is outside 1..={MAX_WIDTH}"),
            );
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad(
                "learning_rate",
                format!("{} is not a positive number", self.learning_rate),
            );
        }
        for (name, beta) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&beta) {
                return bad(name, format!("{beta} is outside [0, 1)"));
            }
        }
        if !(self.epsilon.is_finite() && self.epsilon > 0.0) {
            return bad(
                "epsilon",
                format!("{} is not a positive number", self.epsilon),
            );
        }
        if self.epochs == 0 {
            return bad("epochs", "at least one epoch is needed".into());
        }
        if self.batch_size == 0 {
            return bad("batch_size", "a minibatch needs at least one sample".into());
        }
        if !(self.weight_decay.is_finite()
            && self.weight_decay >= 0.0
            && self.learning_rate * self.weight_decay < 1.0)
        {
            return bad(
                "weight_decay",
                format!(
                    "{} must be >= 0 with learning_rate * weight_decay < 1",
                    self.weight_decay
                ),
            );
        }
        if self.time_budget == Some(Duration::ZERO) {
            return bad("time_budget", "must be positive (or none)".into());
        }
        Ok(())
    }
}

/// Progress report after one epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MlpProgress {
    /// Epochs completed, from 1.
    pub epoch: usize,
    /// The epoch limit ([`MlpSettings::epochs`]).
    pub epochs: usize,
    /// Mean squared error of the standardised torques over this epoch's minibatches
    /// (dimensionless, measured while the weights were being updated).
    pub train_loss: f64,
    /// Validation RMSE after this epoch, N*m.
    pub validation_rmse: f64,
    /// Best validation RMSE so far, N*m (the weights that will be returned).
    pub best_validation_rmse: f64,
    /// Epoch of the best validation RMSE.
    pub best_epoch: usize,
}

/// One dense layer: `out x in` weights and `out` biases.
#[derive(Debug, Clone, PartialEq)]
struct Layer {
    w: DMatrix<f64>,
    b: DVector<f64>,
}

/// The bare network on standardised data.
#[derive(Debug, Clone, PartialEq)]
struct Net {
    layers: Vec<Layer>,
    activation: Activation,
}

/// Activations and back-propagated errors of one batch size.
struct Workspace {
    /// `acts[0]` is the input batch, `acts[l + 1]` the output of layer `l`.
    acts: Vec<DMatrix<f64>>,
    /// `deltas[l]`: loss gradient with respect to layer `l`'s pre-activation.
    deltas: Vec<DMatrix<f64>>,
    /// Transposes of `acts[l]` and of layer `l`'s weights. Explicit copies keep every product a
    /// plain contiguous `gemm` (nalgebra's small-matrix fallback mishandles strided views).
    acts_t: Vec<DMatrix<f64>>,
    weights_t: Vec<DMatrix<f64>>,
}

impl Workspace {
    fn new(sizes: &[usize], batch: usize) -> Self {
        Self {
            acts: sizes.iter().map(|s| DMatrix::zeros(*s, batch)).collect(),
            deltas: sizes[1..]
                .iter()
                .map(|s| DMatrix::zeros(*s, batch))
                .collect(),
            acts_t: sizes[..sizes.len() - 1]
                .iter()
                .map(|s| DMatrix::zeros(batch, *s))
                .collect(),
            weights_t: sizes
                .windows(2)
                .map(|io| DMatrix::zeros(io[0], io[1]))
                .collect(),
        }
    }
}

impl Net {
    /// Glorot-uniform weights and zero biases.
    fn init(sizes: &[usize], activation: Activation, rng: &mut ChaCha8Rng) -> Self {
        let layers = sizes
            .windows(2)
            .map(|io| {
                let (fan_in, fan_out) = (io[0], io[1]);
                let a = (6.0 / (fan_in + fan_out) as f64).sqrt();
                // Drawn row by row so the stream matches the stored row-major order.
                let mut w = DMatrix::zeros(fan_out, fan_in);
                for r in 0..fan_out {
                    for c in 0..fan_in {
                        w[(r, c)] = rng.random_range(-a..a);
                    }
                }
                Layer {
                    w,
                    b: DVector::zeros(fan_out),
                }
            })
            .collect();
        Self { layers, activation }
    }

    fn zeros_like(&self) -> Self {
        Self {
            layers: self
                .layers
                .iter()
                .map(|l| Layer {
                    w: DMatrix::zeros(l.w.nrows(), l.w.ncols()),
                    b: DVector::zeros(l.b.len()),
                })
                .collect(),
            activation: self.activation,
        }
    }

    /// Forward pass over `ws.acts[0]`, filling the other activations.
    fn forward(&self, ws: &mut Workspace) {
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let (before, after) = ws.acts.split_at_mut(l + 1);
            let (input, z) = (&before[l], &mut after[0]);
            z.gemm(1.0, &layer.w, input, 0.0);
            for mut col in z.column_iter_mut() {
                col += &layer.b;
            }
            if l < last {
                z.apply(|v| *v = self.activation.apply(*v));
            }
        }
    }

    /// Backward pass after [`forward`](Self::forward) against targets `y`: writes the gradient
    /// of the mean squared error into `grad` and returns the loss.
    fn backward(&self, ws: &mut Workspace, y: &DMatrix<f64>, grad: &mut Net) -> f64 {
        let last = self.layers.len() - 1;
        let out = &ws.acts[last + 1];
        let count = (out.nrows() * out.ncols()) as f64;
        let mut sse = 0.0;
        let d = &mut ws.deltas[last];
        for ((dv, o), t) in d.iter_mut().zip(out.iter()).zip(y.iter()) {
            let e = o - t;
            sse += e * e;
            *dv = 2.0 * e / count;
        }
        for l in (0..=last).rev() {
            let (lower, upper) = ws.deltas.split_at_mut(l);
            let delta = &upper[0];
            let g = &mut grad.layers[l];
            ws.acts[l].transpose_to(&mut ws.acts_t[l]);
            g.w.gemm(1.0, delta, &ws.acts_t[l], 0.0);
            g.b.fill(0.0);
            for col in delta.column_iter() {
                g.b += col;
            }
            if l > 0 {
                let below = &mut lower[l - 1];
                self.layers[l].w.transpose_to(&mut ws.weights_t[l]);
                below.gemm(1.0, &ws.weights_t[l], delta, 0.0);
                for (dv, a) in below.iter_mut().zip(ws.acts[l].iter()) {
                    *dv *= self.activation.derivative_from_output(*a);
                }
            }
        }
        sse / count
    }

    /// Outputs for standardised inputs `x` (one column per sample).
    fn predict(&self, x: DMatrix<f64>) -> DMatrix<f64> {
        let last = self.layers.len() - 1;
        let mut a = x;
        for (l, layer) in self.layers.iter().enumerate() {
            let mut z = &layer.w * &a;
            for mut col in z.column_iter_mut() {
                col += &layer.b;
            }
            if l < last {
                z.apply(|v| *v = self.activation.apply(*v));
            }
            a = z;
        }
        a
    }

    fn sizes(&self) -> Vec<usize> {
        let mut s = vec![self.layers[0].w.ncols()];
        s.extend(self.layers.iter().map(|l| l.w.nrows()));
        s
    }
}

/// Adam moments.
struct Adam {
    m: Net,
    v: Net,
    step: i32,
}

impl Adam {
    fn new(net: &Net) -> Self {
        Self {
            m: net.zeros_like(),
            v: net.zeros_like(),
            step: 0,
        }
    }

    fn update(&mut self, net: &mut Net, grad: &Net, s: &MlpSettings) {
        self.step = self.step.saturating_add(1);
        let c1 = 1.0 - s.beta1.powi(self.step);
        let c2 = 1.0 - s.beta2.powi(self.step);
        let lr = s.learning_rate;
        let decay = 1.0 - lr * s.weight_decay;
        let moments = self.m.layers.iter_mut().zip(self.v.layers.iter_mut());
        for ((p, g), (m, v)) in net.layers.iter_mut().zip(&grad.layers).zip(moments) {
            let groups = [
                (
                    p.w.as_mut_slice(),
                    g.w.as_slice(),
                    m.w.as_mut_slice(),
                    v.w.as_mut_slice(),
                    decay,
                ),
                (
                    p.b.as_mut_slice(),
                    g.b.as_slice(),
                    m.b.as_mut_slice(),
                    v.b.as_mut_slice(),
                    1.0,
                ),
            ];
            for (p, g, m, v, decay) in groups {
                for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                    *m = s.beta1 * *m + (1.0 - s.beta1) * g;
                    *v = s.beta2 * *v + (1.0 - s.beta2) * g * g;
                    let step = lr * (*m / c1) / ((*v / c2).sqrt() + s.epsilon);
                    *p = *p * decay - step;
                }
            }
        }
    }
}

/// Per-column mean and population standard deviation of a `width x count` matrix (two passes;
/// a constant column gets scale 1).
fn standardisation(data: &DMatrix<f64>) -> (Vec<f64>, Vec<f64>) {
    let count = data.ncols() as f64;
    data.row_iter()
        .map(|row| {
            let mean = row.iter().sum::<f64>() / count;
            let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / count;
            let std = var.sqrt();
            (
                mean,
                if std > 0.0 && std.is_finite() {
                    std
                } else {
                    1.0
                },
            )
        })
        .unzip()
}

/// The states of `samples` as a `3n x len` matrix, one column `[q, qd, qdd]` per sample.
fn input_matrix(samples: &Samples<'_>) -> DMatrix<f64> {
    let n = samples.dof();
    let mut x = DMatrix::zeros(3 * n, samples.len());
    for (s, mut col) in x.column_iter_mut().enumerate() {
        let (q, qd, qdd, _) = samples.row(s);
        for (k, part) in [q, qd, qdd].into_iter().enumerate() {
            col.rows_mut(k * n, n).copy_from_slice(part);
        }
    }
    x
}

/// The torques of `samples` as an `n x len` matrix.
fn output_matrix(samples: &Samples<'_>) -> DMatrix<f64> {
    let n = samples.dof();
    let mut y = DMatrix::zeros(n, samples.len());
    for (s, mut col) in y.column_iter_mut().enumerate() {
        col.copy_from_slice(samples.row(s).3);
    }
    y
}

fn standardise(data: &mut DMatrix<f64>, mean: &[f64], std: &[f64]) {
    for mut col in data.column_iter_mut() {
        for ((v, m), s) in col.iter_mut().zip(mean).zip(std) {
            *v = (*v - m) / s;
        }
    }
}

fn check_finite(samples: &Samples<'_>, what: &str) -> Result<(), IdentifyError> {
    for s in 0..samples.len() {
        let (q, qd, qdd, tau) = samples.row(s);
        if [q, qd, qdd, tau]
            .iter()
            .flat_map(|p| p.iter())
            .any(|v| !v.is_finite())
        {
            return Err(IdentifyError::Invalid(format!(
                "{what} sample {s} has a non-finite value"
            )));
        }
    }
    Ok(())
}

/// Trains a network on `train`, early-stopped on `validation`.
///
/// `observer` is called after every epoch; returning [`ControlFlow::Break`] cancels training
/// with [`IdentifyError::Cancelled`]. The returned model has the weights of the epoch with the
/// lowest validation RMSE. Errors: invalid settings, mismatched joint counts, fewer than two
/// training or no validation samples, non-finite data, more than `MAX_WIDTH / 3` joints, or
/// divergence before any finite validation error.
pub fn fit(
    train: &Samples<'_>,
    validation: &Samples<'_>,
    settings: &MlpSettings,
    observer: &mut dyn FnMut(MlpProgress) -> ControlFlow<()>,
) -> Result<MlpModel, IdentifyError> {
    let start = Instant::now();
    settings.validate()?;
    let n = train.dof();
    validation.check_dof(n)?;
    if 3 * n > MAX_WIDTH {
        return Err(IdentifyError::Invalid(format!(
            "{n} joints make {} inputs, more than the maximum layer width {MAX_WIDTH}",
            3 * n
        )));
    }
    if train.len() < 2 {
        return Err(IdentifyError::TooFewSamples {
            got: train.len(),
            need: 2,
        });
    }
    if validation.is_empty() {
        return Err(IdentifyError::Invalid(
            "the validation set is empty (early stopping needs it)".into(),
        ));
    }
    check_finite(train, "training")?;
    check_finite(validation, "validation")?;

    let mut x = input_matrix(train);
    let mut y = output_matrix(train);
    let (input_mean, input_std) = standardisation(&x);
    let (output_mean, output_std) = standardisation(&y);
    standardise(&mut x, &input_mean, &input_std);
    standardise(&mut y, &output_mean, &output_std);
    let mut xv = input_matrix(validation);
    standardise(&mut xv, &input_mean, &input_std);
    let yv = output_matrix(validation);
    let validation_rmse = |net: &Net| -> f64 {
        let mut sse = 0.0;
        let mut start = 0;
        while start < xv.ncols() {
            let len = PREDICT_CHUNK.min(xv.ncols() - start);
            let out = net.predict(xv.columns(start, len).into_owned());
            for (s, col) in out.column_iter().enumerate() {
                for (j, v) in col.iter().enumerate() {
                    let e = v * output_std[j] + output_mean[j] - yv[(j, start + s)];
                    sse += e * e;
                }
            }
            start += len;
        }
        (sse / (yv.nrows() * yv.ncols()) as f64).sqrt()
    };

    let mut sizes = vec![3 * n];
    sizes.extend(&settings.hidden);
    sizes.push(n);
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let mut net = Net::init(&sizes, settings.activation, &mut rng);
    let mut grad = net.zeros_like();
    let mut adam = Adam::new(&net);

    let m = train.len();
    let batch = settings.batch_size.min(m);
    let mut full = Workspace::new(&sizes, batch);
    let mut remainder = (!m.is_multiple_of(batch)).then(|| Workspace::new(&sizes, m % batch));
    let mut y_full = DMatrix::zeros(n, batch);
    let mut y_rem = DMatrix::zeros(n, m % batch);
    let mut order: Vec<usize> = (0..m).collect();

    let mut best: Option<(f64, usize, Net)> = None;
    'epochs: for epoch in 1..=settings.epochs {
        order.shuffle(&mut rng);
        let mut loss_sum = 0.0;
        let mut seen = 0;
        let mut out_of_time = false;
        for chunk in order.chunks(batch) {
            let (ws, yb) = match (&mut remainder, chunk.len() == batch) {
                (Some(ws), false) => (ws, &mut y_rem),
                _ => (&mut full, &mut y_full),
            };
            for (j, &i) in chunk.iter().enumerate() {
                ws.acts[0].set_column(j, &x.column(i));
                yb.set_column(j, &y.column(i));
            }
            net.forward(ws);
            let loss = net.backward(ws, yb, &mut grad);
            adam.update(&mut net, &grad, settings);
            loss_sum += loss * chunk.len() as f64;
            seen += chunk.len();
            if settings.time_budget.is_some_and(|b| start.elapsed() >= b) {
                out_of_time = true;
                break;
            }
        }
        let train_loss = loss_sum / seen as f64;
        let rmse = validation_rmse(&net);
        if rmse.is_finite() && best.as_ref().is_none_or(|b| rmse < b.0) {
            best = Some((rmse, epoch, net.clone()));
        }
        let (best_rmse, best_epoch) = best.as_ref().map_or((f64::NAN, 0), |b| (b.0, b.1));
        let progress = MlpProgress {
            epoch,
            epochs: settings.epochs,
            train_loss,
            validation_rmse: rmse,
            best_validation_rmse: best_rmse,
            best_epoch,
        };
        if observer(progress).is_break() {
            return Err(IdentifyError::Cancelled);
        }
        let stalled = settings
            .patience
            .is_some_and(|p| p > 0 && best_epoch > 0 && epoch - best_epoch >= p);
        if out_of_time || stalled || !train_loss.is_finite() {
            break 'epochs;
        }
    }
    let Some((_, _, net)) = best else {
        return Err(IdentifyError::Numerical(
            "training diverged before any finite validation error".into(),
        ));
    };
    MlpModel::try_from(MlpParams::new(
        &net,
        input_mean,
        input_std,
        output_mean,
        output_std,
    ))
}

#[cfg(test)]
mod tests;
