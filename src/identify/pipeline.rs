//! One entry point for every identification method: split the dataset, train, measure.
//!
//! [`TrainingRequest`] is what the CLI and the API accept (every field optional: a method, a
//! preset, a seed and overrides); [`train()`] returns the [`ModelDocument`] with the paper's
//! Table 2 row in its metrics.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::mlp::{self, MlpProgress, MlpSettings};
use super::model::{FORMAT, Method, ModelBody, ModelDocument, TrainingSummary, VERSION};
use super::physical::PhysicalModel;
use super::rbf::{Gravity, Mass, Normalisation};
use super::train::{self, Encoding, RbfSettings, Swarm, TrainingProgress};
use super::{IdentifyError, Metrics, Samples, Split};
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
    /// Default `iwoa-rbf`.
    pub method: Option<Method>,
    pub preset: Preset,
    /// Seed of the split and of every random draw of training.
    pub seed: u64,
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
}

impl TrainingRequest {
    pub fn method(&self) -> Method {
        self.method.unwrap_or(Method::IwoaRbf)
    }

    /// The BP settings this request resolves to (`iterations` caps the epochs).
    pub fn mlp_settings(&self) -> Result<MlpSettings, IdentifyError> {
        let base = match self.preset {
            Preset::Default => MlpSettings::default_preset(),
            Preset::Paper => MlpSettings::paper_preset(),
        };
        let s = MlpSettings {
            epochs: self.iterations.unwrap_or(base.epochs),
            patience: self.patience.or(base.patience),
            time_budget: self
                .time_budget_s
                .filter(|t| t.is_finite() && *t > 0.0)
                .map(Duration::from_secs_f64)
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
/// The dataset is split 0.8 / 0.1 / 0.1 with the request's seed; `observer` sees progress;
/// setting `cancel` stops training within one optimiser iteration.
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
    let split = Split::new(&samples, request.seed)?;
    let method = request.method();
    let started = Instant::now();
    let (body, settings, summary) = match method {
        Method::Physical => {
            let model = PhysicalModel::fit(robot, &split.train.view())?;
            let summary = TrainingSummary {
                iterations: 1,
                evaluations: 1,
                termination: "solved".into(),
                history: Vec::new(),
            };
            (ModelBody::Physical(model), serde_json::json!({}), summary)
        }
        Method::IwoaRbf | Method::WoaRbf => {
            let settings = request.rbf_settings()?;
            let (q_min, q_max) = robot.position_limits();
            let ratings: Vec<Option<f64>> =
                robot.joints().iter().map(|j| j.limits.qd_max).collect();
            let scales = train::velocity_scales(&ratings, &split.train.view());
            let norm = Normalisation::new(&q_min, &q_max, &scales);
            let result = train::train_rbf(
                norm,
                split.train.view(),
                split.validation.view(),
                &settings,
                observer,
                cancel,
            )?;
            let termination = match result.termination {
                crate::optim::Termination::Cancelled => "patience".to_owned(),
                other => serde_json::to_value(other)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_owned))
                    .unwrap_or_default(),
            };
            let summary = TrainingSummary {
                iterations: result.iterations,
                evaluations: result.evaluations,
                termination,
                history: result.history,
            };
            let settings = serde_json::to_value(&settings).unwrap_or_default();
            (ModelBody::Rbf(Box::new(result.model)), settings, summary)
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
            let settings = serde_json::to_value(&settings).unwrap_or_default();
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
        dataset_fingerprint: dataset.fingerprint(),
        settings,
        metrics: Metrics::of(body.as_dynamics(), &split, elapsed),
        training: summary,
        model: body,
    };
    Ok(doc)
}
