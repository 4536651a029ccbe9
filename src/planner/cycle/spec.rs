//! A cycle as a document: the body of `POST /v1/robots/{id}/cycles` and of `jouleplan cycle
//! --cycle FILE`, resolved into a [`CycleTask`](super::CycleTask).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::super::{DomainPolicy, DurationSpec, OptimizerSpec, PlanError};
#[cfg(doc)]
use super::plan_cycle_task;
use super::{CycleRequest, CycleTask, SegmentRequest, Waypoint, invalid, reason_of};
use crate::dynamics::Payload;
use crate::field::FieldPath;
use crate::kinematics::PoseSpec;
use crate::planner::target::Target;
use crate::trajectory::{PolyFamily, RestToRest};

/// A waypoint as a document: `{"q": [...]}` (a joint vector, rad) or `{"pose": POSE}` (a
/// tool pose, whose inverse-kinematics branch is chosen for least energy, see
/// [`plan_cycle_task`]), with `stop` and `dwell_s` either way.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct WaypointSpec {
    /// Joint configuration, rad. Give this or `pose`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q: Option<Vec<f64>>,
    /// Pose of the tool centre point, base frame, instead of `q`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<PoseSpec>,
    /// `false`: a fly-by point (not the first or last waypoint).
    #[serde(default = "yes")]
    pub stop: bool,
    /// Time at rest here, s (counted in the takt).
    #[serde(default)]
    pub dwell_s: f64,
}

fn yes() -> bool {
    true
}

/// A segment's payload: given here, or the name of one in the body's `payloads`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum PayloadRef {
    Named(String),
    Given(Payload),
}

/// What a cycle document says of one segment (all optional).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SegmentSpec {
    /// The payload carried on this segment (none if absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub payload: Option<PayloadRef>,
    /// Fixed duration, s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// `[min, max]` duration, s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_range_s: Option<[f64; 2]>,
}

/// The cycle request as a document: what the API and the CLI accept (SI units, rad, s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CycleSpec {
    /// 2 to 32 waypoints; the first and last always stop.
    pub waypoints: Vec<WaypointSpec>,
    /// One per pair of consecutive waypoints, in order (or none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub segments: Vec<SegmentSpec>,
    /// Payloads named once and referred to by `segments[i].payload`.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub payloads: std::collections::BTreeMap<String, Payload>,
    /// The takt: all segment durations plus all dwells, s. Without it every segment needs a
    /// duration or range.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cycle_time_s: Option<f64>,
    /// `paper` (default), `mechanical` or `electrical`.
    #[serde(default = "crate::planner::default_energy_model")]
    pub energy_model: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub regeneration: Option<f64>,
    #[serde(default)]
    pub optimizer: OptimizerSpec,
    /// Degree of every segment's polynomials: 4 to 12; default 4, or 6 with fly-by points
    /// (which need at least 6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub polynomial_degree: Option<usize>,
    /// `velocity` (default) or `acceleration`: what is pinned to zero at stops.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rest_to_rest: Option<String>,
    /// The controller's tick, s: samples fall on it across the cycle.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_period_s: Option<f64>,
    /// Output samples every this many seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sample_period_s: Option<f64>,
    /// `auto` (default), `avoid` or `allow`: whether the cycle may leave the model's training
    /// data coverage, as for a plan (`avoid` keeps every segment inside the data's ranges of q
    /// and qd, widened to take in the waypoints with a ten-thousandth of the range beyond one
    /// outside the data, when the cycle is feasible within them).
    #[schema(value_type = Option<DomainPolicy>)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outside_model_domain: Option<String>,
}

impl CycleSpec {
    /// The request this document describes, when every waypoint is a joint vector (a pose
    /// needs the robot's inverse kinematics: see [`CycleSpec::to_task`] and
    /// [`plan_cycle_task`]).
    ///
    /// # Errors
    /// [`PlanError::Invalid`] naming the field.
    pub fn to_request(&self) -> Result<CycleRequest, PlanError> {
        let task = self.to_task()?;
        if let Some(k) = task.targets.iter().position(Target::is_pose) {
            return Err(invalid(
                FieldPath::key("waypoints").index(k).at("pose"),
                "is a pose: plan the cycle with planner::plan_cycle_task, which chooses its \
                 inverse-kinematics branch",
            ));
        }
        Ok(task.request)
    }

    /// The task this document describes: every waypoint's target (joint vector or pose) and
    /// the request (the `q` of a pose waypoint empty, see [`CycleTask`]).
    ///
    /// # Errors
    /// [`PlanError::Invalid`] naming the field.
    pub fn to_task(&self) -> Result<CycleTask, PlanError> {
        let mut targets = Vec::with_capacity(self.waypoints.len());
        for (k, w) in self.waypoints.iter().enumerate() {
            let at = FieldPath::key("waypoints").index(k);
            targets.push(match (&w.q, &w.pose) {
                (Some(q), None) => Target::Joints(q.clone()),
                (None, Some(p)) => Target::Pose(*p),
                (Some(_), Some(_)) => {
                    return Err(invalid(
                        at.at("pose"),
                        "give either q (a joint vector, rad) or pose, not both",
                    ));
                }
                (None, None) => {
                    return Err(invalid(
                        at.at("q"),
                        "is required: a joint vector, rad (or give pose, a tool pose)",
                    ));
                }
            });
        }
        if let Some(takt) = self.cycle_time_s {
            crate::planner::check_sample_count(self.sample_period_s, self.control_period_s, takt)?;
        }
        let energy_model =
            crate::planner::parse_energy_model(&self.energy_model, self.regeneration)?;
        let rest = crate::planner::parse_rest(self.rest_to_rest.as_deref())?;
        let fly_by = self.waypoints.iter().any(|w| !w.stop);
        let degree = self.polynomial_degree.unwrap_or(match (rest, fly_by) {
            (_, true) | (RestToRest::Acceleration, _) => 6,
            (RestToRest::Velocity, false) => 4,
        });
        let family = PolyFamily::new(degree, rest)
            .map_err(|e| invalid(FieldPath::key("polynomial_degree"), e.to_string()))?;
        for (name, p) in &self.payloads {
            p.validate(&FieldPath::key("payloads").at(name))
                .map_err(|e| invalid(e.field().clone(), reason_of(&e.to_string())))?;
        }
        let segments = self
            .segments
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let at = FieldPath::key("segments").index(k);
                let payload = match &s.payload {
                    None => None,
                    Some(PayloadRef::Given(p)) => Some(p.clone()),
                    Some(PayloadRef::Named(name)) => {
                        Some(self.payloads.get(name).cloned().ok_or_else(|| {
                            invalid(
                                at.at("payload"),
                                format!("names no entry of payloads: {name:?}"),
                            )
                        })?)
                    }
                };
                let duration = match (s.duration_s, s.duration_range_s) {
                    (Some(t), None) => Some(DurationSpec::Fixed(t)),
                    (None, Some([a, b])) => Some(DurationSpec::Range(a, b)),
                    (None, None) => None,
                    (Some(_), Some(_)) => {
                        return Err(invalid(
                            at.at("duration_range_s"),
                            "give either duration_s or duration_range_s, not both",
                        ));
                    }
                };
                Ok(SegmentRequest { payload, duration })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let request = CycleRequest {
            waypoints: self
                .waypoints
                .iter()
                .zip(&targets)
                .map(|(w, t)| Waypoint {
                    q: t.joints().map(<[f64]>::to_vec).unwrap_or_default(),
                    stop: w.stop,
                    dwell_s: w.dwell_s,
                })
                .collect(),
            segments,
            cycle_time_s: self.cycle_time_s,
            energy_model,
            optimizer: self.optimizer,
            family,
            control_period_s: self.control_period_s,
            sample_period_s: self.sample_period_s,
            outside_model_domain: crate::planner::parse_domain_policy(
                self.outside_model_domain.as_deref(),
            )?,
        };
        Ok(CycleTask { targets, request })
    }
}
