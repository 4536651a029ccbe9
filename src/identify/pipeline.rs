//! One entry point for every identification method: split the dataset, train, measure.
//!
//! [`TrainingRequest`] is what the CLI and the API accept (every field optional: a method, a
//! preset, a seed and overrides); [`train()`] returns the [`ModelDocument`] with the paper's
//! Table 2 row in its metrics.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::coverage::Coverage;
use super::greybox::{self, Gate, GreyBoxModel};
use super::mlp::{self, MlpProgress, MlpSettings};
use super::model::{FORMAT, Method, ModelBody, ModelDocument, TrainingSummary, VERSION};
use super::physical::PhysicalModel;
use super::rbf::{Gravity, Mass, Normalisation, RbfModel};
use super::train::{self, Encoding, RbfSettings, Swarm, TrainingProgress};
use super::{IdentifyError, Metrics, SampleSet, Samples, Split, SplitKind};
use crate::dataset::Dataset;
use crate::optim::LambdaSchedule;
use crate::robot::Robot;

/// A budget preset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Small: under a minute for 2000 samples on 2 cores.
    #[default]
    Default,
    /// The paper's `Q = 200`, `Tmax = 400`, `mu = 1.03`.
    Paper,
}

/// Neuron counts `[M, C, G]` when the potential form of `G^` is asked for without counts: a
/// potential needs about four times the per-joint network's neurons for the same accuracy (one
/// weight each instead of one per joint).
pub const POTENTIAL_NEURONS: [usize; 3] = [64, 8, 480];

/// What to train: a method, a preset, a seed and optional overrides of the preset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingRequest {
    /// Default [`Method::DEFAULT`].
    pub method: Option<Method>,
    pub preset: Preset,
    /// Seed of the split and of every random draw of training.
    pub seed: u64,
    /// `time` (default: contiguous blocks in record order) or `random` (the paper's shuffled
    /// 0.8 / 0.1 / 0.1).
    pub split: Option<SplitKind>,
    /// Whales (RBF methods).
    pub population: Option<usize>,
    /// Iteration budget (RBF methods) or epoch limit (BP).
    pub iterations: Option<usize>,
    /// Singer map parameter (IWOA).
    pub mu: Option<f64>,
    /// IWOA's learning-target schedule: `as_printed` or `normalised`.
    pub lambda_schedule: Option<LambdaSchedule>,
    /// `hybrid` (default) or `full`.
    pub encoding: Option<Encoding>,
    /// Neuron counts `[M, C, G]` (upper bounds for hybrid, fixed for full).
    pub neurons: Option<[usize; 3]>,
    /// Coulomb-friction extension of the RBF model (default true).
    pub friction: Option<bool>,
    /// Hybrid: `network` (default, one output per joint) or `potential` (`G^` the gradient of
    /// a scalar RBF network; its default G size is 480).
    pub gravity: Option<Gravity>,
    /// Hybrid: `chain` (default, M^'s neurons grouped by the serial chain's structure) or
    /// `shared` (one layer for every entry).
    pub mass: Option<Mass>,
    /// Hybrid: largest M network during the search (0 = the final size).
    pub search_m_neurons: Option<usize>,
    /// Hybrid: training samples each whale is fitted on during the search (0 = all).
    pub search_samples: Option<usize>,
    /// Stop after this many iterations without improvement.
    pub patience: Option<usize>,
    /// Full encoding: samples per fitness evaluation.
    pub batch_size: Option<usize>,
    /// Wall-time budget, s.
    pub time_budget_s: Option<f64>,
    /// Tie the RBF ridge's floor to the noise level estimated from the physical model's
    /// residual. Default: on for `grey-box`, off for `iwoa-rbf` / `woa-rbf` (on the paper's
    /// dataset with 1 % noise it raised their random-split test error from 1.32 % to 1.69 %;
    /// on short or narrow logs it keeps their extrapolation bounded).
    pub noise_floor: Option<bool>,
}

impl TrainingRequest {
    pub fn method(&self) -> Method {
        self.method.unwrap_or(Method::DEFAULT)
    }

    /// The split this request resolves to.
    pub fn split(&self) -> SplitKind {
        self.split.unwrap_or_default()
    }

    /// The BP settings this request resolves to (`iterations` caps the epochs).
    pub fn mlp_settings(&self) -> Result<MlpSettings, IdentifyError> {
        let base = match self.preset {
            Preset::Default => MlpSettings::default_preset(),
            Preset::Paper => MlpSettings::paper_preset(),
        };
        if let Some(t) = self.time_budget_s
            && !(t.is_finite() && (0.0..=super::MAX_TIME_BUDGET_S).contains(&t))
        {
            return Err(IdentifyError::InvalidSetting {
                name: "time_budget_s".into(),
                reason: format!(
                    "must be a finite number of seconds in [0, {}], got {t:?}",
                    super::MAX_TIME_BUDGET_S
                ),
            });
        }
        let s = MlpSettings {
            epochs: self.iterations.unwrap_or(base.epochs),
            patience: self.patience.or(base.patience),
            time_budget: self
                .time_budget_s
                .and_then(super::time_budget)
                .or(base.time_budget),
            seed: self.seed,
            ..base
        };
        s.validate()?;
        Ok(s)
    }

    /// The RBF settings this request resolves to.
    pub fn rbf_settings(&self) -> Result<RbfSettings, IdentifyError> {
        let swarm = match self.method() {
            Method::WoaRbf => Swarm::Woa,
            _ => Swarm::Iwoa,
        };
        let base = match self.preset {
            Preset::Default => RbfSettings::default_preset(swarm),
            Preset::Paper => RbfSettings::paper_preset(swarm),
        };
        let s = RbfSettings {
            population: self.population.unwrap_or(base.population),
            iterations: self.iterations.unwrap_or(base.iterations),
            mu: self.mu.unwrap_or(base.mu),
            lambda_schedule: self.lambda_schedule.unwrap_or(base.lambda_schedule),
            encoding: self.encoding.unwrap_or(base.encoding),
            neurons: self.neurons.unwrap_or(match (self.encoding, self.gravity) {
                (Some(Encoding::Full), _) => [4, 4, 8],
                (_, Some(Gravity::Potential)) => POTENTIAL_NEURONS,
                _ => base.neurons,
            }),
            gravity: self.gravity.unwrap_or(base.gravity),
            // The full encoding has one shared M layer (the paper's): it is what its document
            // says, and asking it for the chain form is an error.
            mass: match (self.encoding.unwrap_or(base.encoding), self.mass) {
                (Encoding::Full, Some(Mass::Chain)) => {
                    return Err(IdentifyError::InvalidSetting {
                        name: "mass".into(),
                        reason: "the full encoding has one shared M layer; chain needs the \
                                 hybrid encoding"
                            .into(),
                    });
                }
                (Encoding::Full, _) => Mass::Shared,
                (_, mass) => mass.unwrap_or(base.mass),
            },
            friction: self.friction.unwrap_or(base.friction),
            search_m_neurons: self.search_m_neurons.unwrap_or(base.search_m_neurons),
            search_samples: self.search_samples.unwrap_or(base.search_samples),
            patience: self.patience.unwrap_or(base.patience),
            batch_size: self.batch_size.unwrap_or(base.batch_size),
            time_budget_s: self.time_budget_s.unwrap_or(base.time_budget_s),
            seed: self.seed,
            ..base
        };
        s.validate()?;
        Ok(s)
    }
}

/// Trains the requested identifier on `dataset` (recorded from `robot`).
///
/// The dataset is split 0.8 / 0.1 / 0.1 ([`SplitKind::Time`] by default: in record order;
/// [`SplitKind::Random`]: shuffled with the request's seed); every choice a method makes on
/// validation (the RBF search and refinement, BP's early stopping, the grey-box fading) sees
/// the validation part only. `observer` sees progress; setting `cancel` stops training within
/// one optimiser iteration.
pub fn train(
    robot: &Robot,
    dataset: &Dataset,
    request: &TrainingRequest,
    observer: &mut dyn FnMut(&TrainingProgress),
    cancel: Option<&AtomicBool>,
) -> Result<ModelDocument, IdentifyError> {
    let n = robot.dof();
    if dataset.joints() != n {
        return Err(IdentifyError::JointCount {
            got: dataset.joints(),
            expected: n,
        });
    }
    let samples = Samples::new(
        n,
        dataset.q_flat(),
        dataset.qd_flat(),
        dataset.qdd_flat(),
        dataset.tau_flat(),
    )?;
    let kind = request.split();
    let split = Split::of_kind(&samples, kind, request.seed)?;
    train_on_split(
        robot,
        dataset.fingerprint(),
        &split,
        request,
        observer,
        cancel,
    )
}

/// [`train()`] on an explicit split (its kind taken from the request, for the document).
pub fn train_on_split(
    robot: &Robot,
    dataset_fingerprint: String,
    split: &Split,
    request: &TrainingRequest,
    observer: &mut dyn FnMut(&TrainingProgress),
    cancel: Option<&AtomicBool>,
) -> Result<ModelDocument, IdentifyError> {
    let n = robot.dof();
    split.train.view().check_dof(n)?;
    let kind = request.split();
    let method = request.method();
    let started = Instant::now();
    let coverage = Coverage::of_robot(robot, &split.train.view())?;
    let (body, settings, summary) = match method {
        Method::Physical => {
            let model = PhysicalModel::fit(robot, &split.train.view())?;
            let summary = TrainingSummary {
                iterations: 1,
                evaluations: 1,
                termination: "solved".into(),
                history: Vec::new(),
            };
            (
                ModelBody::Physical(model),
                serde_json::json!({"split": kind}),
                summary,
            )
        }
        Method::IwoaRbf | Method::WoaRbf => {
            let mut settings = request.rbf_settings()?;
            // The noise level from the physical model's residual (what no rigid-body model
            // explains: noise, or unmodelled effects, an upper bound on the noise either way).
            if request.noise_floor == Some(true)
                && let Ok(physical) = PhysicalModel::fit(robot, &split.train.view())
            {
                let r = greybox::residual_set(&physical, &split.train.view());
                settings.min_log10_ridge = noise_floor(&r.tau, &split.train);
            }
            let result = fit_rbf(
                robot,
                &split.train,
                &split.validation,
                &settings,
                observer,
                cancel,
            )?;
            let summary = rbf_summary(&result);
            let settings = settings_json(&settings, kind);
            (ModelBody::Rbf(Box::new(result.model)), settings, summary)
        }
        Method::GreyBox => {
            let mut settings = request.rbf_settings()?;
            let physical = PhysicalModel::fit(robot, &split.train.view())?;
            let train_r = greybox::residual_set(&physical, &split.train.view());
            if request.noise_floor != Some(false) {
                settings.min_log10_ridge = noise_floor(&train_r.tau, &train_r);
            }
            let val_r = greybox::residual_set(&physical, &split.validation.view());
            let result = fit_rbf(robot, &train_r, &val_r, &settings, observer, cancel)?;
            let summary = rbf_summary(&result);
            let model = choose_gate(physical, result.model, &coverage, &split.validation.view());
            let mut settings = settings_json(&settings, kind);
            if let Some(obj) = settings.as_object_mut() {
                obj.insert(
                    "gate_width".into(),
                    serde_json::json!(model.gate.as_ref().map(|g| g.width)),
                );
            }
            (ModelBody::GreyBox(Box::new(model)), settings, summary)
        }
        Method::Bp => {
            let settings = request.mlp_settings()?;
            let mut epochs_run = 0;
            let model = mlp::fit(
                &split.train.view(),
                &split.validation.view(),
                &settings,
                &mut |p: MlpProgress| {
                    epochs_run = p.epoch;
                    observer(&TrainingProgress {
                        iteration: p.epoch,
                        total: p.epochs,
                        best_error: p.best_validation_rmse,
                        evaluations: p.epoch as u64,
                        elapsed_s: started.elapsed().as_secs_f64(),
                        refinement: None,
                    });
                    if cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
                        ControlFlow::Break(())
                    } else {
                        ControlFlow::Continue(())
                    }
                },
            )?;
            let summary = TrainingSummary {
                iterations: epochs_run,
                evaluations: epochs_run as u64,
                termination: "best_validation".into(),
                history: Vec::new(),
            };
            let settings = settings_json(&settings, kind);
            (ModelBody::Mlp(Box::new(model)), settings, summary)
        }
    };
    let elapsed = started.elapsed().as_secs_f64();
    let doc = ModelDocument {
        format: FORMAT.into(),
        version: VERSION,
        method,
        dof: n,
        robot: robot.name().to_owned(),
        seed: request.seed,
        dataset_fingerprint,
        settings,
        metrics: Metrics::of_split(body.as_dynamics(), split, kind, elapsed),
        training: summary,
        model: body,
        coverage: Some(coverage),
    };
    Ok(doc)
}

/// The ridge floor ([`train::ridge_floor`]) for fitting `targets` with the noise estimated from
/// the residual `residual` (row-major, in the set's order).
fn noise_floor(residual: &[f64], targets: &SampleSet) -> Option<f64> {
    let n = targets.dof.max(1);
    let sigma = train::noise_estimate(residual, n);
    let rows = targets.len();
    let mut var = 0.0;
    for j in 0..n {
        let col: Vec<f64> = (0..rows).map(|s| targets.tau[s * n + j]).collect();
        let mean = col.iter().sum::<f64>() / rows.max(1) as f64;
        var += col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / rows.max(1) as f64;
    }
    train::ridge_floor(sigma, rows, var / n as f64)
}

/// The resolved settings as JSON with the split kind added.
fn settings_json<T: Serialize>(settings: &T, kind: SplitKind) -> serde_json::Value {
    let mut value = serde_json::to_value(settings).unwrap_or_default();
    if let Some(obj) = value.as_object_mut() {
        obj.insert("split".into(), serde_json::json!(kind));
    }
    value
}

fn rbf_summary(result: &train::RbfTraining) -> TrainingSummary {
    let termination = match result.termination {
        crate::optim::Termination::Cancelled => "patience".to_owned(),
        other => serde_json::to_value(other)
            .ok()
            .and_then(|v| v.as_str().map(str::to_owned))
            .unwrap_or_default(),
    };
    TrainingSummary {
        iterations: result.iterations,
        evaluations: result.evaluations,
        termination,
        history: result.history.clone(),
    }
}

/// RBF training of `train` against `validation` with the robot's normalisation.
fn fit_rbf(
    robot: &Robot,
    train_set: &SampleSet,
    validation: &SampleSet,
    settings: &train::RbfSettings,
    observer: &mut dyn FnMut(&TrainingProgress),
    cancel: Option<&AtomicBool>,
) -> Result<train::RbfTraining, IdentifyError> {
    let (q_min, q_max) = robot.position_limits();
    let ratings: Vec<Option<f64>> = robot.joints().iter().map(|j| j.limits.qd_max).collect();
    let scales = train::velocity_scales(&ratings, &train_set.view());
    let norm = Normalisation::new(&q_min, &q_max, &scales);
    train::train_rbf(
        norm,
        train_set.view(),
        validation.view(),
        settings,
        observer,
        cancel,
    )
}

/// Multiples of the coverage radius the grey-box fading width is chosen among (then no
/// fading), smallest first: on a tie the more cautious one is kept.
const GATE_WIDTHS: [f64; 4] = [0.5, 1.0, 2.0, 4.0];

/// The grey-box model with the residual's fading chosen on `validation` (the lowest RMSE; ties
/// keep the narrower fading).
fn choose_gate(
    physical: PhysicalModel,
    residual: RbfModel,
    coverage: &Coverage,
    validation: &Samples<'_>,
) -> GreyBoxModel {
    let base = coverage.radius.max(1e-3);
    let mut candidates: Vec<Option<Gate>> = GATE_WIDTHS
        .iter()
        .map(|k| {
            Some(Gate {
                coverage: coverage.clone(),
                width: k * base,
            })
        })
        .collect();
    candidates.push(None);
    let mut best: Option<(f64, GreyBoxModel)> = None;
    for gate in candidates {
        let model = GreyBoxModel {
            physical: physical.clone(),
            residual: residual.clone(),
            gate,
        };
        let e = train::rmse(&model, validation);
        if best.as_ref().is_none_or(|(b, _)| e < *b) {
            best = Some((e, model));
        }
    }
    match best {
        Some((_, model)) => model,
        None => GreyBoxModel {
            physical,
            residual,
            gate: None,
        },
    }
}
