use super::super::objective::{Integrand, Smoothing};
use super::fly_by::*;
use super::*;
use crate::dynamics::RigidBodyModel;
use crate::energy::Quadrature;
use crate::optim::Objective;
use crate::optim::problem::{central_differences, gradient_error};
use crate::trajectory::SegmentFamily;

const FIXTURE: &str = include_str!("../../../fixtures/robots/food-robot-6dof.json");

fn setup() -> (Robot, RigidBodyModel) {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let model = RigidBodyModel::new(&robot).unwrap();
    (robot, model)
}

fn small() -> OptimizerSpec {
    OptimizerSpec {
        population: 8,
        iterations: 8,
        refine_iterations: 24,
        ..OptimizerSpec::default()
    }
}

fn waypoint(q: [f64; 6], stop: bool, dwell_s: f64) -> Waypoint {
    Waypoint {
        q: q.to_vec(),
        stop,
        dwell_s,
    }
}

/// Home, above the pick, pick, above the place, place (a pick-and-place line's cycle, open).
fn pick_and_place(fly_by: bool) -> CycleRequest {
    CycleRequest {
        waypoints: vec![
            waypoint([0.0, 0.3, -0.6, 0.0, 0.4, 0.0], true, 0.0),
            waypoint([0.8, 0.6, -0.3, 0.2, 0.6, 0.5], !fly_by, 0.0),
            waypoint([0.9, 0.9, -0.1, 0.2, 0.8, 0.6], true, 0.3),
            waypoint([-0.4, 0.6, -0.4, -0.1, 0.5, -0.3], !fly_by, 0.0),
            waypoint([-0.5, 0.9, -0.2, -0.1, 0.7, -0.4], true, 0.2),
        ],
        segments: vec![
            SegmentRequest::default(),
            SegmentRequest::default(),
            carrying(),
            carrying(),
        ],
        cycle_time_s: Some(9.0),
        energy_model: EnergyModel::Paper,
        optimizer: small(),
        family: PolyFamily::new(6, RestToRest::Velocity).unwrap(),
        control_period_s: None,
        sample_period_s: None,
        outside_model_domain: DomainPolicy::Auto,
    }
}

fn carrying() -> SegmentRequest {
    SegmentRequest {
        payload: Some(Payload {
            mass_kg: 2.0,
            com_m: [0.0, 0.0, 0.08],
            inertia_kg_m2: [0.004, 0.004, 0.002, 0.0, 0.0, 0.0],
        }),
        duration: None,
    }
}

#[test]
fn a_cycle_of_two_waypoints_is_the_single_plan() {
    let (robot, model) = setup();
    let (a, b) = (
        [0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
        [1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
    );
    for degree in [4, 8] {
        let family = PolyFamily::new(degree, RestToRest::Velocity).unwrap();
        let req = CycleRequest {
            waypoints: vec![waypoint(a, true, 0.5), waypoint(b, true, 0.0)],
            segments: vec![],
            cycle_time_s: Some(3.5),
            energy_model: EnergyModel::Paper,
            optimizer: small(),
            family,
            control_period_s: None,
            sample_period_s: None,
            outside_model_domain: DomainPolicy::Auto,
        };
        let cycle = plan_cycle(&robot, &model, &req, None).unwrap();
        let single = super::super::plan(
            &robot,
            &model,
            &PlanRequest {
                start: a.to_vec(),
                goal: b.to_vec(),
                duration: DurationSpec::Fixed(3.0),
                energy_model: EnergyModel::Paper,
                optimizer: small(),
                sample_period_s: None,
                time_weight: 0.0,
                family,
                control_period_s: None,
                outside_model_domain: DomainPolicy::Allow,
            },
            None,
        )
        .unwrap();
        assert_eq!(cycle.segments.len(), 1);
        let seg = &cycle.segments[0];
        assert_eq!(seg.duration_s, 3.0);
        assert_eq!(seg.polynomials, single.polynomials, "degree {degree}");
        assert_eq!(seg.assessment.energy_j, single.energy_j);
        // The cycle adds the holding energy of the dwell, a constant.
        let dwell = cycle.waypoints[0].dwell_energy_j;
        assert!(dwell > 0.0);
        assert!((cycle.energy_j - single.energy_j - dwell).abs() < 1e-9 * cycle.energy_j);
        assert!((cycle.cycle_time_s - 3.5).abs() < 1e-12);
    }
}

/// Position, velocity and acceleration at the end of segment k and the start of k + 1.
fn junction(cycle: &Cycle, k: usize) -> [(f64, f64); 18] {
    let trajs = cycle.trajectories().unwrap();
    let (a, b) = (&trajs[k], &trajs[k + 1]);
    let mut out = [(0.0, 0.0); 18];
    for i in 0..6 {
        let (p, q) = (a.joints[i], b.joints[i]);
        let t = a.duration;
        out[i] = (p.position(t), q.position(0.0));
        out[6 + i] = (p.velocity(t), q.velocity(0.0));
        out[12 + i] = (p.acceleration(t), q.acceleration(0.0));
    }
    out
}

/// Three points on a line in joint space, passed through at the middle.
fn through_the_middle(energy_model: EnergyModel) -> CycleRequest {
    let (a, b) = (
        [-0.4, 0.2, -0.6, -0.4, 0.3, -0.8],
        [0.8, 0.9, 0.2, 0.5, 1.1, 0.9],
    );
    let mid: Vec<f64> = a.iter().zip(&b).map(|(x, y)| 0.5 * (x + y)).collect();
    CycleRequest {
        waypoints: vec![
            waypoint(a, true, 0.0),
            Waypoint {
                q: mid,
                stop: false,
                dwell_s: 0.0,
            },
            waypoint(b, true, 0.0),
        ],
        segments: vec![],
        cycle_time_s: Some(3.0),
        energy_model,
        optimizer: small(),
        family: PolyFamily::new(6, RestToRest::Velocity).unwrap(),
        control_period_s: None,
        sample_period_s: None,
        outside_model_domain: DomainPolicy::Auto,
    }
}

#[test]
fn fly_by_points_are_continuous_and_the_takt_is_kept() {
    let (robot, model) = setup();
    let mut req = through_the_middle(EnergyModel::Mechanical);
    // The fly-by search converges slowly from the stop plan (see the module docs).
    req.optimizer.refine_iterations = 400;
    let cycle = plan_cycle(&robot, &model, &req, None).unwrap();
    let report = cycle.solver.fly_by.as_ref().unwrap();
    assert!(report.accepted, "{report:?}");
    assert!(report.coordinates > 0 && report.iterations > 0);
    let total: f64 = cycle.segments.iter().map(|s| s.duration_s).sum();
    assert!((total - 3.0).abs() < 1e-9, "takt {total}");
    for (x, y) in junction(&cycle, 0) {
        assert!((x - y).abs() < 1e-9, "fly-by: {x} vs {y}");
    }
    let moving = cycle.waypoints[1]
        .qd
        .iter()
        .fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(
        moving > 0.1,
        "the robot passes the fly-by point moving: {moving}"
    );
    // Every waypoint is reached exactly and every segment is within the limits.
    let trajs = cycle.trajectories().unwrap();
    for (k, t) in trajs.iter().enumerate() {
        for i in 0..6 {
            assert!((t.joints[i].position(0.0) - req.waypoints[k].q[i]).abs() < 1e-9);
            assert!((t.joints[i].position(t.duration) - req.waypoints[k + 1].q[i]).abs() < 1e-9);
            assert!(t.joints[i].velocity(0.0).abs() < 1e-12 || k > 0);
        }
        assert!(cycle.segments[k].assessment.within_limits);
    }
    // Kept only because it saves energy against stopping at the same takt.
    assert!(cycle.saving_percent.vs_stop_optimal_split > 0.0);
}

/// The fly-by search whitens every segment's shape coordinates (`fly_by_search`): on this
/// cycle (out through a fly-by point to a place, and back) raw coordinates saved 5.6 % against
/// stopping, whitened ones 15.0 % (known dynamics, default settings, measured as this test
/// does).
#[test]
fn the_whitened_fly_by_search_saves_a_tenth_against_stopping() {
    let (robot, model) = setup();
    let home = [0.0, 0.4, -0.8, -0.5, 0.3, -1.0];
    let req = CycleRequest {
        waypoints: vec![
            waypoint(home, true, 0.0),
            waypoint([0.6, 0.7, -0.4, 0.0, 0.8, 0.2], false, 0.0),
            waypoint([1.2, 1.0, 0.0, 0.6, 1.2, 1.5], true, 0.5),
            waypoint(home, true, 0.0),
        ],
        segments: vec![],
        cycle_time_s: Some(7.0),
        optimizer: OptimizerSpec::default(),
        ..pick_and_place(true)
    };
    let cycle = plan_cycle(&robot, &model, &req, None).unwrap();
    let report = cycle.solver.fly_by.as_ref().unwrap();
    assert!(report.accepted, "{report:?}");
    let saving = cycle.saving_percent.vs_stop_optimal_split;
    assert!(saving >= 10.0, "{saving} % against stopping");
}

/// A fly-by search that finds no motion within the ratings (here: a takt a hair above the
/// shortest one that stopping allows, and a budget of 16 iterations) stops at every point,
/// says why, and still reports the work it did.
#[test]
fn a_fly_by_search_that_finds_nothing_reports_its_work() {
    let (robot, model) = setup();
    let mut req = through_the_middle(EnergyModel::Paper);
    req.cycle_time_s = Some(1.72);
    req.optimizer.refine_iterations = 4;
    let cycle = plan_cycle(&robot, &model, &req, None).unwrap();
    let report = cycle.solver.fly_by.as_ref().unwrap();
    assert!(!report.accepted, "{report:?}");
    assert!(
        report
            .reason
            .as_deref()
            .is_some_and(|r| r.starts_with("no fly-by motion")),
        "{report:?}"
    );
    assert!(report.energy_j.is_none() && report.kept_fraction == 0.0);
    assert!(
        report.iterations > 0 && report.evaluations > 0 && report.coordinates > 0,
        "{report:?}"
    );
    assert!(
        report
            .start_energy_j
            .is_some_and(|e| e.is_finite() && e > 0.0)
    );
    assert!(cycle.solver.evaluations >= report.evaluations);
    assert_eq!(cycle.energy_j, cycle.baselines.stop_optimal_split.energy_j);
    assert!(cycle.waypoints[1].qd.iter().all(|v| *v == 0.0));
}

#[test]
fn a_fly_by_that_saves_nothing_stops_and_says_why() {
    let (robot, model) = setup();
    let req = pick_and_place(true);
    let cycle = plan_cycle(&robot, &model, &req, None).unwrap();
    let report = cycle.solver.fly_by.as_ref().unwrap();
    if report.accepted {
        assert!(cycle.saving_percent.vs_stop_optimal_split > 0.0);
    } else {
        assert!(report.reason.is_some());
        assert_eq!(cycle.energy_j, cycle.baselines.stop_optimal_split.energy_j);
        assert!(
            cycle
                .waypoints
                .iter()
                .all(|w| w.qd.iter().all(|v| *v == 0.0))
        );
    }
}

#[test]
fn the_optimal_split_is_no_worse_than_the_equal_split() {
    let (robot, model) = setup();
    let mut req = pick_and_place(false);
    req.family = PolyFamily::paper();
    let cycle = plan_cycle(&robot, &model, &req, None).unwrap();
    let b = &cycle.baselines;
    let equal = b.stop_equal_split.as_ref().unwrap();
    assert!(
        equal
            .durations_s
            .windows(2)
            .all(|w| (w[0] - w[1]).abs() < 1e-12)
    );
    assert!(b.stop_optimal_split.energy_j < equal.energy_j);
    // Without fly-by points the plan is the optimal split.
    assert_eq!(cycle.energy_j, b.stop_optimal_split.energy_j);
    let sum: f64 = b.stop_optimal_split.durations_s.iter().sum();
    assert!((sum + 0.5 - 9.0).abs() < 1e-9);
    assert!(cycle.saving_percent.vs_trapezoid.is_some_and(|s| s > 0.0));
}

#[test]
fn samples_cover_the_cycle_with_dwells_at_rest() {
    let (robot, model) = setup();
    let mut req = pick_and_place(false);
    req.family = PolyFamily::paper();
    req.control_period_s = Some(0.25);
    let cycle = plan_cycle(&robot, &model, &req, None).unwrap();
    let samples = cycle.samples.as_ref().unwrap();
    assert_eq!(samples.len(), 37);
    let last = samples.last().unwrap();
    assert_eq!(last.t, 9.0);
    assert!(last.qd.iter().all(|v| v.abs() < 1e-12));
    for (a, b) in last.q.iter().zip(&req.waypoints[4].q) {
        assert!((a - b).abs() < 1e-9);
    }
    // The pick's dwell starts when segment 1 ends.
    let arrive = cycle.segments[1].start_s + cycle.segments[1].duration_s;
    for s in samples
        .iter()
        .filter(|s| s.t > arrive && s.t < arrive + 0.3)
    {
        assert!(s.qd.iter().all(|v| *v == 0.0));
        assert_eq!(s.q, req.waypoints[2].q);
    }
}

#[test]
fn a_takt_too_short_names_the_shortest_feasible_takt() {
    let (robot, model) = setup();
    let mut req = pick_and_place(false);
    req.cycle_time_s = Some(1.0);
    match plan_cycle(&robot, &model, &req, None) {
        Err(PlanError::Infeasible {
            shortest_duration_s: Some(t),
            reason,
        }) => {
            assert!(t > 1.0 && reason.contains("cycle_time_s"), "{reason}");
            // The takt it names is feasible.
            req.cycle_time_s = Some(t * 1.05);
            req.optimizer.iterations = 4;
            assert!(plan_cycle(&robot, &model, &req, None).is_ok());
        }
        other => panic!("{other:?}"),
    }
}

fn field_of(r: Result<Cycle, PlanError>) -> String {
    match r {
        Err(PlanError::Invalid { field, .. }) => field.json_pointer(),
        other => panic!("{other:?}"),
    }
}

#[test]
fn bad_cycles_are_rejected_with_the_field_named() {
    let (robot, model) = setup();
    let plan = |req: &CycleRequest| plan_cycle(&robot, &model, req, None);
    let mut req = pick_and_place(true);
    req.waypoints[0].stop = false;
    assert_eq!(field_of(plan(&req)), "/waypoints/0/stop");
    let mut req = pick_and_place(true);
    req.family = PolyFamily::paper();
    assert_eq!(field_of(plan(&req)), "/polynomial_degree");
    let mut req = pick_and_place(false);
    req.segments.pop();
    assert_eq!(field_of(plan(&req)), "/segments");
    let mut req = pick_and_place(false);
    req.cycle_time_s = None;
    assert_eq!(field_of(plan(&req)), "/segments/0/duration_s");
    let mut req = pick_and_place(false);
    req.waypoints[3].q[2] = f64::NAN;
    assert_eq!(field_of(plan(&req)), "/waypoints/3/q/2");
    let mut req = pick_and_place(false);
    req.waypoints[1].dwell_s = -1.0;
    assert_eq!(field_of(plan(&req)), "/waypoints/1/dwell_s");
    let mut req = pick_and_place(false);
    req.segments[2].payload.as_mut().unwrap().mass_kg = -2.0;
    assert_eq!(field_of(plan(&req)), "/segments/2/payload/mass_kg");
    let mut req = pick_and_place(false);
    req.waypoints.truncate(1);
    req.segments.clear();
    assert_eq!(field_of(plan(&req)), "/waypoints");
}

#[test]
fn the_document_names_payloads_once_and_checks_references() {
    let text = r#"{
        "waypoints": [{"q": [0, 0.3, -0.6, 0, 0.4, 0]}, {"q": [0.8, 0.6, -0.3, 0.2, 0.6, 0.5], "stop": false},
                      {"q": [0.9, 0.9, -0.1, 0.2, 0.8, 0.6], "dwell_s": 0.3}],
        "payloads": {"tray": {"mass_kg": 2.0, "com_m": [0, 0, 0.1]}},
        "segments": [{"payload": "tray"}, {"payload": {"mass_kg": 1.0}, "duration_s": 2.0}],
        "cycle_time_s": 6.0
    }"#;
    let spec: CycleSpec = serde_json::from_str(text).unwrap();
    let req = spec.to_request().unwrap();
    assert_eq!(req.family.degree(), 6, "fly-by points default to degree 6");
    assert_eq!(req.segments[0].payload.as_ref().unwrap().mass_kg, 2.0);
    assert_eq!(req.segments[1].duration, Some(DurationSpec::Fixed(2.0)));
    assert!(!req.waypoints[1].stop && req.waypoints[2].stop);
    let bad = text.replace(r#""payload": "tray""#, r#""payload": "box""#);
    let spec: CycleSpec = serde_json::from_str(&bad).unwrap();
    match spec.to_request() {
        Err(PlanError::Invalid { field, reason }) => {
            assert_eq!(field.json_pointer(), "/segments/0/payload");
            assert!(reason.contains("box"));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn the_split_shares_the_budget_by_least_energy() {
    // Two segments: one is cheap when long, the other flat: the first takes the time.
    let a = vec![(1.0, 10.0), (2.0, 4.0), (3.0, 2.0)];
    let b = vec![(1.0, 5.0), (2.0, 5.0), (3.0, 5.0)];
    let d = split_budget(&[a, b], 4.0).unwrap();
    assert!((d[0] + d[1] - 4.0).abs() < 1e-12);
    assert!(
        (d[0] - 3.0).abs() < 0.05 && (d[1] - 1.0).abs() < 0.05,
        "{d:?}"
    );
    // Infeasible: the lowest durations exceed the budget.
    let a = vec![(3.0, 1.0), (4.0, 1.0)];
    assert!(split_budget(&[a.clone(), a], 5.0).is_none());
}

fn pose_cycle(pick: serde_json::Value) -> CycleSpec {
    serde_json::from_value(serde_json::json!({
        "waypoints": [
            {"q": [0.0, 0.3, -0.6, 0.0, 0.4, 0.0]},
            pick,
            {"q": [-0.5, 0.9, -0.2, -0.1, 0.7, -0.4]}
        ],
        "cycle_time_s": 7.0,
        "optimizer": small()
    }))
    .unwrap()
}

#[test]
fn a_pose_waypoint_gets_the_branch_of_least_estimated_energy() {
    let (robot, model) = setup();
    let taught = [0.36, 0.33, 0.36, -1.08, 0.01, 2.79];
    let pose = crate::kinematics::fk(&robot, &taught).unwrap();
    let spec = pose_cycle(serde_json::json!({"pose": pose.to_spec(), "dwell_s": 0.3}));
    let task = spec.to_task().unwrap();
    assert!(task.targets[1].is_pose() && task.request.waypoints[1].q.is_empty());
    let strip = |mut c: Cycle| {
        c.solver.solve_time_s = 0.0;
        if let Some(b) = c.branches.as_mut() {
            b.solve_time_s = 0.0;
        }
        c
    };
    let cycle = strip(plan_cycle_task(&robot, &model, &task, None).unwrap());
    let report = cycle.branches.as_ref().unwrap();
    assert_eq!(report.waypoints.len(), 1);
    let w = &report.waypoints[0];
    assert_eq!(w.waypoint, 1);
    assert!(w.candidates.len() >= 2, "{report:?}");
    assert!(w.candidates.len() <= MAX_BRANCHES_PER_WAYPOINT);
    assert_eq!(
        report.segment_searches,
        2 * w.candidates.len(),
        "one quick search per pair of candidates per segment"
    );
    // The chosen branch has the least estimate, which is the cycle's.
    let chosen = &w.candidates[w.chosen];
    assert_eq!(chosen.estimate_j, report.estimate_j);
    for c in &w.candidates {
        assert!(c.estimate_j.is_none_or(|e| e >= chosen.estimate_j.unwrap()));
    }
    // The cycle passes the chosen configuration, which reproduces the pose.
    assert_eq!(cycle.waypoints[1].q, chosen.q);
    let got = crate::kinematics::fk(&robot, &chosen.q).unwrap();
    assert!(got.position_error(&pose) < 1e-9);
    assert!(got.orientation_error(&pose) < 1e-9);
    let end = &cycle.trajectories().unwrap()[0];
    let (mut q, mut qd, mut qdd) = (vec![0.0; 6], vec![0.0; 6], vec![0.0; 6]);
    end.eval(end.duration, &mut q, &mut qd, &mut qdd).unwrap();
    let reached = crate::kinematics::fk(&robot, &q).unwrap();
    assert!(reached.position_error(&pose) < 1e-9);
    // Deterministic.
    let again = strip(plan_cycle_task(&robot, &model, &task, None).unwrap());
    assert_eq!(again, cycle);
}

#[test]
fn pose_waypoints_are_checked_naming_the_field() {
    let (robot, model) = setup();
    let q = serde_json::json!([0.9, 0.9, -0.1, 0.2, 0.8, 0.6]);
    let pose =
        serde_json::json!({"position_m": [0.9, 0.3, 0.4], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]});
    let field = |spec: CycleSpec| match spec.to_task() {
        Err(PlanError::Invalid { field, .. }) => field,
        other => panic!("{other:?}"),
    };
    let wp = FieldPath::key("waypoints").index(1);
    assert_eq!(
        field(pose_cycle(serde_json::json!({"q": q, "pose": pose}))),
        wp.at("pose")
    );
    assert_eq!(
        field(pose_cycle(serde_json::json!({"dwell_s": 0.1}))),
        wp.at("q")
    );
    match pose_cycle(serde_json::json!({"pose": pose})).to_request() {
        Err(PlanError::Invalid { field, .. }) => assert_eq!(field, wp.at("pose")),
        other => panic!("{other:?}"),
    }
    let far =
        serde_json::json!({"position_m": [4.0, 0.0, 0.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]});
    let task = pose_cycle(serde_json::json!({"pose": far}))
        .to_task()
        .unwrap();
    match plan_cycle_task(&robot, &model, &task, None) {
        Err(PlanError::Unreachable { field, .. }) => assert_eq!(field, wp.at("pose")),
        other => panic!("{other:?}"),
    }
}

/// The fly-by objective of three waypoints passed through at the middle (two segments, the
/// second taking what the takt leaves), at a point away from any optimum.
fn fly_by_objective_parts(tied: bool) -> (Layout, Vec<f64>) {
    let n = 6;
    let families = vec![
        SegmentFamily::new(7, false, true).unwrap(),
        SegmentFamily::new(7, true, false).unwrap(),
    ];
    let req = through_the_middle(EnergyModel::Paper);
    let mut dim = 1 + 3 * n;
    let mut shape_var = Vec::new();
    for f in &families {
        shape_var.push(dim);
        dim += n * f.free();
    }
    let layout = Layout {
        n,
        dur_var: vec![Some(0), None],
        d0: vec![1.5, 1.5],
        eliminated: Some((1, 3.0)),
        fly_var: vec![None, Some(1), None],
        vscale: vec![1.0; n],
        ascale: vec![2.0; n],
        shape_var,
        families,
        q: req.waypoints.iter().map(|w| w.q.clone()).collect(),
        dim,
        tied,
    };
    let x: Vec<f64> = (0..dim)
        .map(|j| 0.05 * ((j as f64 * 0.7).sin() + 0.3))
        .collect();
    (layout, x)
}

/// The fly-by search's gradient (each segment at its own coordinates, by the chain rule through
/// the states at its nodes, durations included) against central differences of the whole
/// cycle, where no limit binds and far out where the kinematic penalty does, with the jumps
/// free and tied. Measured: 8e-9 to 3e-8 of the largest entry off, the whole cycle's forward
/// differences 7e-7 to 1.1e-5.
#[test]
fn the_fly_by_gradient_is_closer_to_central_differences_than_whole_differences() {
    let (robot, model) = setup();
    let power = PowerModel::new(&robot, EnergyModel::Paper).unwrap();
    let ratings = JointRatings::of(&robot);
    let tau_max: Vec<Option<f64>> = robot.joints().iter().map(|j| j.limits.tau_max).collect();
    let rule = Quadrature::composite(6, 2);
    let spans = [
        Span {
            lo: 1.0,
            hi: f64::INFINITY,
            fixed: false,
        },
        Span {
            lo: 1.0,
            hi: f64::INFINITY,
            fixed: false,
        },
    ];
    for tied in [false, true] {
        let (layout, x) = fly_by_objective_parts(tied);
        let objective = CycleObjective {
            layout: &layout,
            integrands: (0..2)
                .map(|_| Integrand {
                    dynamics: &model,
                    power: &power,
                    tau_max: &tau_max,
                    time_weight: 0.0,
                    quad: rule.clone(),
                    smooth: Some(Smoothing {
                        power_eps: vec![1.0; 6],
                        penalty: 1e3,
                    }),
                })
                .collect(),
            nodes: layout
                .families
                .iter()
                .map(|f| rule.nodes.iter().map(|&s| f.basis_at(s)).collect())
                .collect(),
            checks: layout
                .families
                .iter()
                .map(|f| (0..=8).map(|j| f.basis_at(j as f64 / 8.0)).collect())
                .collect(),
            limits: &ratings.limits,
            spans: &spans,
            penalty: 1e3,
            jump_penalty: 50.0,
        };
        let dim = layout.dim;
        // Where no limit binds, and far out, where the kinematic penalty does.
        let mut near = None;
        for (point, size) in [
            (x.clone(), 1.0),
            (x.iter().map(|v| 40.0 * v).collect(), 40.0),
        ] {
            let fx = objective.value(&point);
            let h: Vec<f64> = point.iter().map(|v| 1e-6 * (1.0 + v.abs())).collect();
            let mut sparse = vec![0.0; dim];
            let cost = objective.forward_gradient(&point, fx, &h, &mut sparse);
            assert!(cost > 0 && cost < dim as u64, "cost {cost} of {dim}");
            let dense: Vec<f64> = (0..dim)
                .map(|j| {
                    let mut y = point.clone();
                    y[j] += h[j];
                    (objective.value(&y) - fx) / h[j]
                })
                .collect();
            // The reference: central differences.
            let (central, scale) = central_differences(&objective, &point, 1e-5);
            assert!(scale > 1.0, "a gradient to compare: {scale}");
            let (e_sparse, e_dense) = (
                gradient_error(&sparse, &central, scale),
                gradient_error(&dense, &central, scale),
            );
            assert!(
                e_sparse < 1e-7 && e_sparse < e_dense,
                "tied {tied}, size {size}: by segment {e_sparse:e}, whole {e_dense:e} off the \
                 central differences"
            );
            near.get_or_insert((sparse, dense));
        }
        let (sparse, dense) = near.unwrap();
        // A batch is its candidates one by one, bit for bit, where the limits bind (the
        // kinematic excess is remembered per joint within a batch).
        let far: Vec<f64> = x.iter().map(|v| 40.0 * v).collect();
        let mut batch = far.clone();
        for j in 0..dim {
            let mut y = far.clone();
            y[j] += 1e-3 * (1.0 + y[j].abs());
            batch.extend(y);
        }
        let mut values = vec![0.0; dim + 1];
        objective.values(&batch, &mut values);
        let one_by_one: Vec<f64> = batch.chunks(dim).map(|y| objective.value(y)).collect();
        assert_eq!(values, one_by_one, "tied {tied}");
        // The duration of the first segment moves the second (the takt is kept), and the
        // acceleration jumps count only while they are free.
        assert!(dense[0].abs() > 0.0);
        let jumps = 1 + 2 * 6..1 + 3 * 6;
        assert_eq!(
            sparse[jumps.clone()].iter().all(|g| *g == 0.0),
            tied,
            "{:?}",
            &sparse[jumps]
        );
    }
}

/// A cycle made from a black-box model stays inside the ranges its data covered (widened to
/// the waypoints) by default, as a plan does; a physical model's cycle may leave them, and the
/// document says which policy was applied and how far the segments went.
#[test]
fn a_cycle_from_a_black_box_stays_inside_its_data_by_default() {
    use crate::planner::tests::{Boxed, WithDomain};
    let (robot, model) = setup();
    let mut req = pick_and_place(false);
    req.family = PolyFamily::new(8, RestToRest::Velocity).unwrap();
    req.segments = vec![SegmentRequest::default(); 4];
    // The data covered exactly the box of the waypoints, and every speed the ratings allow.
    let q: Vec<[f64; 2]> = (0..6)
        .map(|j| {
            req.waypoints
                .iter()
                .fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], w| {
                    [lo.min(w.q[j]), hi.max(w.q[j])]
                })
        })
        .collect();
    let outside = |c: &Cycle| {
        c.trajectories()
            .unwrap()
            .iter()
            .flat_map(|t| {
                t.joints.iter().zip(&q).map(|(j, [lo, hi])| {
                    let x = j.extrema(t.duration);
                    (lo - x.position.min.value).max(x.position.max.value - hi)
                })
            })
            .fold(0.0, f64::max)
    };
    let physical = WithDomain {
        inner: model,
        domain: Boxed {
            q: q.clone(),
            qd: vec![[-10.0, 10.0]; 6],
            qdd: vec![[-100.0, 100.0]; 6],
        },
        physical: true,
    };
    assert_eq!(req.outside_model_domain, DomainPolicy::Auto);
    let free = plan_cycle(&robot, &physical, &req, None).unwrap();
    let report = free.model_domain.clone().unwrap();
    assert_eq!(report.policy, DomainPolicy::Allow);
    assert!(!report.within_ranges);
    // The premise: left free, the degree-8 segments swing past the waypoints' box.
    assert!(outside(&free) > 0.01, "{}", outside(&free));
    assert!(
        report.outside && report.outside_fraction > 0.0,
        "{report:?}"
    );
    let black_box = WithDomain {
        physical: false,
        ..physical
    };
    let kept = plan_cycle(&robot, &black_box, &req, None).unwrap();
    let report = kept.model_domain.clone().unwrap();
    assert_eq!(report.policy, DomainPolicy::Avoid);
    assert!(report.within_ranges, "{report:?}");
    assert!(outside(&kept) <= 1e-8, "{}", outside(&kept));
    assert!(kept.segments.iter().all(|s| s.assessment.within_limits));
    // The fence costs energy (the free cycle is the better one on the true dynamics); the
    // controller's trapezoid baseline runs at the fenced cycle's durations.
    assert!(kept.energy_j >= free.energy_j - 1e-9 * free.energy_j);
    let trapezoid = kept.baselines.trapezoid.as_ref().unwrap();
    let durations: Vec<f64> = kept.segments.iter().map(|s| s.duration_s).collect();
    assert_eq!(trapezoid.durations_s, durations);
    // A bad policy names the field.
    let spec: CycleSpec = serde_json::from_value(serde_json::json!({
        "waypoints": [{"q": [0, 0, 0, 0, 0, 0]}, {"q": [0.1, 0.1, 0.1, 0.1, 0.1, 0.1]}],
        "cycle_time_s": 3.0,
        "outside_model_domain": "never"
    }))
    .unwrap();
    let err = spec.to_request().unwrap_err();
    assert!(
        err.to_string()
            .starts_with("outside_model_domain: unknown policy"),
        "{err}"
    );
}
