//! Plan ends given as joint vectors or as tool poses, and the choice of the least-energy
//! inverse-kinematics branch.
//!
//! Wherever a plan or a cycle takes a joint vector it takes a pose instead ([`Target`]): a JSON
//! array is a joint vector (rad), an object is a pose `{"position_m": [x, y, z],
//! "quaternion_wxyz": [w, x, y, z]}` (the conventions of [`crate::kinematics`]). A pose is
//! resolved by [`Arm::ik`] with the default [`IkSettings`] (deterministic), seeded with the
//! other end's joint vector, into every branch inside the joint limits.
//!
//! [`plan_task`] then plans every pair of branches, at most [`MAX_BRANCH_PAIRS`] of them, the
//! pairs nearest in joint space first (Euclidean distance from the start's to the goal's joint
//! vector, ties in the order of the IK solutions), each with the same planner and the same
//! settings ([`plan`], seed included), in parallel, and returns the plan of least objective
//! (the energy, plus `time_weight` times the duration for a free duration), ties to the
//! nearer pair. The plan carries the pairs it compared in [`BranchReport`]. Same request,
//! same plan.

use std::fmt;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use rayon::prelude::*;
use serde::de::{self, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::{DurationSpec, Plan, PlanError, PlanRequest, plan};
use crate::dynamics::InverseDynamics;
use crate::field::{FieldPath, Segment};
use crate::kinematics::{Arm, IkSettings, KinematicsError, Pose, PoseSpec};
use crate::robot::Robot;

/// The most branch pairs one plan compares (nearest first).
pub const MAX_BRANCH_PAIRS: usize = 16;

/// A configuration a plan or a cycle is to reach: a joint vector or a tool pose.
///
/// In a document a JSON array is a joint vector (rad, one entry per joint) and an object a
/// pose; anything else is rejected naming the field.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[serde(untagged)]
pub enum Target {
    /// Joint configuration, rad.
    Joints(Vec<f64>),
    /// Pose of the tool centre point, base frame: every inverse-kinematics branch is planned.
    Pose(PoseSpec),
}

impl From<Vec<f64>> for Target {
    fn from(q: Vec<f64>) -> Self {
        Self::Joints(q)
    }
}

impl From<PoseSpec> for Target {
    fn from(p: PoseSpec) -> Self {
        Self::Pose(p)
    }
}

impl Target {
    /// The joint vector, if this is one.
    pub fn joints(&self) -> Option<&[f64]> {
        match self {
            Self::Joints(q) => Some(q),
            Self::Pose(_) => None,
        }
    }

    pub fn is_pose(&self) -> bool {
        matches!(self, Self::Pose(_))
    }
}

impl<'de> Deserialize<'de> for Target {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct TargetVisitor;
        impl<'de> Visitor<'de> for TargetVisitor {
            type Value = Target;

            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(
                    "a joint vector (an array of numbers, rad) or a pose {\"position_m\": \
                     [x, y, z], \"quaternion_wxyz\": [w, x, y, z]}",
                )
            }

            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Target, A::Error> {
                let mut q = Vec::new();
                while let Some(v) = seq.next_element::<f64>()? {
                    q.push(v);
                }
                Ok(Target::Joints(q))
            }

            fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Target, A::Error> {
                PoseSpec::deserialize(de::value::MapAccessDeserializer::new(map)).map(Target::Pose)
            }
        }
        d.deserialize_any(TargetVisitor)
    }
}

/// A plan request whose ends may be poses: what a plan document describes.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanTask {
    pub start: Target,
    pub goal: Target,
    /// Everything else. Its `start` and `goal` are the joint vectors of joint-vector ends and
    /// empty for poses; [`plan_task`] fills them in per branch.
    pub request: PlanRequest,
}

/// One pair of branches a plan compared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PlanBranch {
    /// Start configuration, rad (the given one for a joint-vector start).
    pub start: Vec<f64>,
    /// Goal configuration, rad.
    pub goal: Vec<f64>,
    /// Euclidean distance from `start` to `goal` in joint space, rad: the order of the pairs.
    pub distance_rad: f64,
    /// Whether a plan within every limit was found.
    pub feasible: bool,
    /// Predicted energy of this pair's plan, J (feasible pairs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub energy_j: Option<f64>,
    /// Its move time, s (feasible pairs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// Why no plan was found (infeasible pairs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// The inverse-kinematics branches a plan with a pose end compared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BranchReport {
    /// Index in `compared` of the pair whose plan this is.
    pub chosen: usize,
    /// The pairs planned, nearest first.
    pub compared: Vec<PlanBranch>,
    /// Inverse-kinematics solutions of the start pose (absent for a joint-vector start).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_solutions: Option<usize>,
    /// Inverse-kinematics solutions of the goal pose (absent for a joint-vector goal).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_solutions: Option<usize>,
    /// Pairs not planned because of the bound ([`MAX_BRANCH_PAIRS`], the farthest ones).
    pub skipped_pairs: usize,
    /// Wall time of every branch's plan together, s.
    pub solve_time_s: f64,
}

/// `field` of a pose with the rest of an IK error's field (`pose.position_m[2]`) appended.
fn under(field: &FieldPath, inner: &FieldPath) -> FieldPath {
    let mut out = field.clone();
    for s in inner.segments().iter().skip(1) {
        out = match s {
            Segment::Key(k) => out.at(k),
            Segment::Index(i) => out.index(*i),
        };
    }
    out
}

/// A kinematics error about the pose at `field` as a planning error.
pub(crate) fn pose_error(e: KinematicsError, field: &FieldPath) -> PlanError {
    match e {
        KinematicsError::Invalid {
            field: inner,
            reason,
        } => PlanError::Invalid {
            field: under(field, &inner),
            reason,
        },
        KinematicsError::Unsupported(reason) => PlanError::Invalid {
            field: field.clone(),
            reason: format!("a pose needs inverse kinematics: {reason}"),
        },
        KinematicsError::Unreachable {
            distance_m,
            angle_rad,
            closest_q,
        } => PlanError::Unreachable {
            field: field.clone(),
            distance_m,
            angle_rad,
            closest_q,
        },
    }
}

/// Every branch inside the limits of the pose `spec` (named `field`), nearest `seed` first
/// (lexicographically without one). A seed that is not a valid joint vector is not used.
pub(crate) fn branches(
    arm: &Arm,
    spec: &PoseSpec,
    field: &FieldPath,
    seed: Option<&[f64]>,
) -> Result<Vec<Vec<f64>>, PlanError> {
    let pose = Pose::from_spec(spec, field).map_err(|e| match e {
        KinematicsError::Invalid { field, reason } => PlanError::Invalid { field, reason },
        other => pose_error(other, field),
    })?;
    let seed = seed.filter(|s| arm.check_q(&FieldPath::root(), s).is_ok());
    let solutions = arm
        .ik(&pose, seed, &IkSettings::default())
        .map_err(|e| pose_error(e, field))?;
    Ok(solutions.into_iter().map(|s| s.q).collect())
}

/// Euclidean distance in joint space, rad.
pub(crate) fn joint_distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

/// Plans a task whose ends may be poses (see the [module documentation](self)); a task of two
/// joint vectors is [`plan`] itself, and its plan has no `branches`.
///
/// # Errors
/// As [`plan`]; a pose no joint vector inside the limits reaches is
/// [`PlanError::Unreachable`] naming it; when no pair gives a feasible plan,
/// [`PlanError::Infeasible`] listing every pair's reason.
pub fn plan_task(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    task: &PlanTask,
    cancel: Option<&AtomicBool>,
) -> Result<Plan, PlanError> {
    let (start_field, goal_field) = (FieldPath::key("start"), FieldPath::key("goal"));
    let arm = Arm::new(robot);
    let starts = match &task.start {
        Target::Joints(q) => vec![q.clone()],
        Target::Pose(p) => branches(&arm, p, &start_field, task.goal.joints())?,
    };
    let goals = match &task.goal {
        Target::Joints(q) => vec![q.clone()],
        // Seeded with the start's joint vector (its nearest branch for a pose).
        Target::Pose(p) => branches(&arm, p, &goal_field, starts.first().map(Vec::as_slice))?,
    };
    if !task.start.is_pose() && !task.goal.is_pose() {
        let mut request = task.request.clone();
        request.start = starts.into_iter().next().unwrap_or_default();
        request.goal = goals.into_iter().next().unwrap_or_default();
        return plan(robot, dynamics, &request, cancel);
    }
    let started = Instant::now();
    let mut pairs: Vec<(usize, usize, f64)> = Vec::with_capacity(starts.len() * goals.len());
    for (i, s) in starts.iter().enumerate() {
        for (j, g) in goals.iter().enumerate() {
            pairs.push((i, j, joint_distance(s, g)));
        }
    }
    // Nearest first; ties in the order of the solutions (stable sort).
    pairs.sort_by(|a, b| a.2.total_cmp(&b.2));
    let skipped_pairs = pairs.len().saturating_sub(MAX_BRANCH_PAIRS);
    pairs.truncate(MAX_BRANCH_PAIRS);
    let results: Vec<Result<Plan, PlanError>> = pairs
        .par_iter()
        .map(|&(i, j, _)| {
            let mut request = task.request.clone();
            request.start = starts[i].clone();
            request.goal = goals[j].clone();
            plan(robot, dynamics, &request, cancel)
        })
        .collect();
    let objective = |p: &Plan| match task.request.duration {
        DurationSpec::Range(..) => p.energy_j + task.request.time_weight * p.duration_s,
        DurationSpec::Fixed(_) => p.energy_j,
    };
    let mut compared = Vec::with_capacity(pairs.len());
    // The best feasible plan so far: its index in `compared`, its objective, the plan.
    let mut best: Option<(usize, f64, Plan)> = None;
    let mut shortest: Option<f64> = None;
    for (index, (&(i, j, distance_rad), result)) in pairs.iter().zip(results).enumerate() {
        let mut branch = PlanBranch {
            start: starts[i].clone(),
            goal: goals[j].clone(),
            distance_rad,
            feasible: false,
            energy_j: None,
            duration_s: None,
            reason: None,
        };
        match result {
            Ok(p) => {
                branch.feasible = true;
                branch.energy_j = Some(p.energy_j);
                branch.duration_s = Some(p.duration_s);
                let value = objective(&p);
                if best.as_ref().is_none_or(|(_, v, _)| value < *v) {
                    best = Some((index, value, p));
                }
            }
            Err(PlanError::Infeasible {
                reason,
                shortest_duration_s,
            }) => {
                if let Some(t) = shortest_duration_s {
                    shortest = Some(shortest.map_or(t, |s: f64| s.min(t)));
                }
                branch.reason = Some(reason);
            }
            // A request error or a cancellation is the same for every branch.
            Err(other) => return Err(other),
        }
        compared.push(branch);
    }
    let Some((chosen, _, mut chosen_plan)) = best else {
        let reasons: Vec<String> = compared
            .iter()
            .enumerate()
            .map(|(k, b)| format!("branch {k}: {}", b.reason.as_deref().unwrap_or("?")))
            .collect();
        return Err(PlanError::Infeasible {
            reason: format!(
                "no inverse-kinematics branch of the pose gives a feasible move ({} compared): {}",
                compared.len(),
                reasons.join("; ")
            ),
            shortest_duration_s: shortest,
        });
    };
    chosen_plan.branches = Some(BranchReport {
        chosen,
        compared,
        start_solutions: task.start.is_pose().then_some(starts.len()),
        goal_solutions: task.goal.is_pose().then_some(goals.len()),
        skipped_pairs,
        solve_time_s: started.elapsed().as_secs_f64(),
    });
    Ok(chosen_plan)
}
