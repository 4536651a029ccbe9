use super::*;
use crate::dynamics::RigidBodyModel;
use crate::trajectory::test_util::leaning_quartic;

const FIXTURE: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");

fn setup() -> (Robot, RigidBodyModel) {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let model = RigidBodyModel::new(&robot).unwrap();
    (robot, model)
}

fn request(duration: DurationSpec) -> PlanRequest {
    PlanRequest {
        start: vec![0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
        goal: vec![1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
        duration,
        energy_model: EnergyModel::Paper,
        optimizer: OptimizerSpec {
            population: 12,
            iterations: 15,
            ..OptimizerSpec::default()
        },
        sample_period_s: Some(0.5),
        time_weight: 0.0,
        family: PolyFamily::paper(),
        control_period_s: None,
        outside_model_domain: DomainPolicy::default(),
    }
}

#[test]
fn plan_meets_boundary_conditions_and_limits() {
    let (robot, model) = setup();
    let req = request(DurationSpec::Fixed(3.0));
    let plan = plan(&robot, &model, &req, None).unwrap();
    // The document names its ends, which its polynomials meet.
    assert_eq!((&plan.start, &plan.goal), (&req.start, &req.goal));
    let traj = plan.trajectory().unwrap();
    let (mut q, mut qd, mut qdd) = (vec![0.0; 6], vec![0.0; 6], vec![0.0; 6]);
    traj.eval(0.0, &mut q, &mut qd, &mut qdd).unwrap();
    assert_eq!(q, req.start);
    assert!(qd.iter().all(|v| *v == 0.0));
    traj.eval(3.0, &mut q, &mut qd, &mut qdd).unwrap();
    for (a, b) in q.iter().zip(&req.goal) {
        assert!((a - b).abs() < 1e-12);
    }
    assert!(
        qd.iter().all(|v| *v == 0.0),
        "end velocities exactly zero: {qd:?}"
    );
    assert!(plan.margins.position.iter().all(|m| *m >= -1e-12));
    assert!(plan.margins.qd.iter().all(|m| m.unwrap() >= -1e-9));
    assert!(plan.margins.tau.iter().all(|m| m.unwrap() >= 0.0));
    let samples = plan.samples.as_ref().unwrap();
    assert_eq!(samples.len(), 7);
    assert_eq!(samples.last().unwrap().t, 3.0);
    assert!(plan.energy_j > 0.0 && plan.energy_j.is_finite());
    // The optimum is no worse than the cubic, a member of the family, under the same model.
    assert!(plan.energy_j <= plan.baselines.cubic.assessment.energy_j * (1.0 + 1e-9));
}

#[test]
fn same_seed_same_plan() {
    let (robot, model) = setup();
    let req = request(DurationSpec::Fixed(3.0));
    let a = plan(&robot, &model, &req, None).unwrap();
    let b = plan(&robot, &model, &req, None).unwrap();
    assert_eq!(a.polynomials, b.polynomials);
    assert_eq!(a.energy_j, b.energy_j);
    // The seed drives the swarm: without the deterministic polish, seeds differ.
    let mut raw = req.clone();
    raw.optimizer.polish = false;
    let c = plan(&robot, &model, &raw, None).unwrap();
    raw.optimizer.seed = 99;
    let d = plan(&robot, &model, &raw, None).unwrap();
    assert_ne!(c.polynomials, d.polynomials);
    // The polish never makes the swarm's answer worse.
    assert!(a.energy_j <= c.energy_j * (1.0 + 1e-12));
}

#[test]
fn too_short_a_duration_is_rejected_with_the_shortest_feasible() {
    let (robot, model) = setup();
    let err = plan(&robot, &model, &request(DurationSpec::Fixed(0.5)), None).unwrap_err();
    let PlanError::Infeasible {
        shortest_duration_s: Some(shortest),
        reason,
    } = err
    else {
        panic!("expected infeasible, got {err:?}");
    };
    assert!(reason.contains("shortest feasible duration"), "{reason}");
    assert!(shortest > 0.5);
    // Just above it a plan exists, and in a free range the duration is never shorter.
    plan(
        &robot,
        &model,
        &request(DurationSpec::Fixed(shortest * 1.001)),
        None,
    )
    .unwrap();
    let free = plan(
        &robot,
        &model,
        &request(DurationSpec::Range(0.5, 4.0)),
        None,
    )
    .unwrap();
    assert!(free.duration_s >= shortest && free.duration_s <= 4.0);
}

#[test]
fn torque_ratings_are_never_broken() {
    let text = FIXTURE.replace("\"tau_max\": 200.0", "\"tau_max\": 20.0");
    let robot = Robot::from_json(&text).unwrap();
    let model = RigidBodyModel::new(&robot).unwrap();
    let err = plan(&robot, &model, &request(DurationSpec::Fixed(3.0)), None).unwrap_err();
    assert!(matches!(err, PlanError::Infeasible { .. }), "{err:?}");
    assert!(err.to_string().contains("|tau|"), "{err}");
}

#[test]
fn bad_requests_name_the_field() {
    let (robot, model) = setup();
    let mut req = request(DurationSpec::Fixed(3.0));
    req.goal[4] = -0.5;
    let err = plan(&robot, &model, &req, None).unwrap_err();
    let PlanError::Invalid { field, .. } = &err else {
        panic!("{err:?}")
    };
    assert_eq!(field.json_pointer(), "/goal/4");
    let mut req = request(DurationSpec::Fixed(f64::NAN));
    assert!(matches!(
        plan(&robot, &model, &req, None),
        Err(PlanError::Invalid { .. })
    ));
    req.duration = DurationSpec::Range(3.0, 2.0);
    let err = plan(&robot, &model, &req, None).unwrap_err();
    assert!(err.to_string().starts_with("duration_range_s"), "{err}");
    let mut req = request(DurationSpec::Fixed(3.0));
    req.optimizer.population = 2;
    let err = plan(&robot, &model, &req, None).unwrap_err();
    assert!(err.to_string().starts_with("optimizer.population"), "{err}");
}

/// An independent search of the family: coordinate-wise golden-section polishing from several
/// starts of the exact (reporting-rule) energy over the unit box.
fn polished_optimum(robot: &Robot, model: &RigidBodyModel, req: &PlanRequest) -> f64 {
    let power = PowerModel::new(robot, req.energy_model).unwrap();
    let limits = JointRatings::of(robot).limits;
    let DurationSpec::Fixed(tf) = req.duration else {
        unreachable!()
    };
    let iv: Vec<(f64, f64)> = (0..6)
        .map(|i| trajectory::feasible_k(req.start[i], req.goal[i], tf, &limits[i]).unwrap())
        .collect();
    let quad = Quadrature::composite(100, 4);
    let energy_of = |s: &[f64]| -> f64 {
        let k: Vec<f64> = s
            .iter()
            .zip(&iv)
            .map(|(u, r)| trajectory::k_from_unit(*u, *r))
            .collect();
        let t = Trajectory::quartic(&req.start, &req.goal, &k, tf).unwrap();
        energy::energy(&t, model, &power, &quad).unwrap().total_j
    };
    let mut best = f64::INFINITY;
    for start in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let mut s = vec![start; 6];
        for _sweep in 0..6 {
            for i in 0..6 {
                let (mut a, mut b) = (0.0f64, 1.0f64);
                let g = 0.618_033_988_749_895;
                for _ in 0..40 {
                    let (c, d) = (b - g * (b - a), a + g * (b - a));
                    let mut sc = s.clone();
                    sc[i] = c;
                    let mut sd = s.clone();
                    sd[i] = d;
                    if energy_of(&sc) < energy_of(&sd) {
                        b = d
                    } else {
                        a = c
                    }
                }
                // Compare the interior optimum with both ends of the interval.
                let mut cand = s.clone();
                let mut best_v = f64::INFINITY;
                for v in [0.0, 0.5 * (a + b), 1.0] {
                    cand[i] = v;
                    let e = energy_of(&cand);
                    if e < best_v {
                        best_v = e;
                        s[i] = v;
                    }
                }
            }
        }
        best = best.min(energy_of(&s));
    }
    best
}

#[test]
fn known_dynamics_plan_is_within_half_a_percent_of_the_family_optimum() {
    let (robot, model) = setup();
    let mut req = request(DurationSpec::Fixed(3.0));
    req.optimizer.population = 30;
    req.optimizer.iterations = 60;
    req.sample_period_s = None;
    let planned = plan(&robot, &model, &req, None).unwrap();
    let optimum = polished_optimum(&robot, &model, &req);
    assert!(
        planned.energy_j <= optimum * 1.005,
        "planned {} J vs independent optimum {optimum} J",
        planned.energy_j
    );
}

#[test]
fn reported_energy_agrees_with_dense_integration() {
    let (robot, model) = setup();
    let req = request(DurationSpec::Fixed(3.0));
    let planned = plan(&robot, &model, &req, None).unwrap();
    let traj = planned.trajectory().unwrap();
    let power = PowerModel::new(&robot, req.energy_model).unwrap();
    let n = 10_000;
    let h = traj.duration / (n - 1) as f64;
    let (mut q, mut qd, mut qdd, mut tau) =
        (vec![0.0; 6], vec![0.0; 6], vec![0.0; 6], vec![0.0; 6]);
    let mut dense = 0.0;
    for s in 0..n {
        traj.eval((s as f64 * h).min(traj.duration), &mut q, &mut qd, &mut qdd)
            .unwrap();
        model.inverse_dynamics(&q, &qd, &qdd, &mut tau);
        let p: f64 = (0..6).map(|i| power.power(i, tau[i], qd[i])).sum();
        dense += if s == 0 || s == n - 1 {
            0.5 * h * p
        } else {
            h * p
        };
    }
    assert!(
        ((planned.energy_j - dense) / dense).abs() < 1e-3,
        "{} vs {dense}",
        planned.energy_j
    );
}

/// The batched objective splits the population by thread count: the plan (made from the shipped
/// RBF model, whose batch path is dense products) must not depend on it, with a fixed and with
/// a free duration.
#[test]
fn the_plan_does_not_depend_on_the_thread_count() {
    let (robot, _) = setup();
    let model = crate::dynamics::tests::shipped_model();
    for duration in [DurationSpec::Fixed(3.0), DurationSpec::Range(1.0, 8.0)] {
        let req = request(duration);
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut plan = pool.install(|| plan(&robot, &model, &req, None).unwrap());
            plan.solver.solve_time_s = 0.0;
            serde_json::to_string(&plan).unwrap()
        };
        let one = on(1);
        assert_eq!(one, on(2));
        assert_eq!(one, on(3));
    }
}

/// The richer family's gradient refinement works on an identified model as on the known
/// dynamics: from the shipped RBF model the degree-8 plan of the README's first move is found
/// well below the quartic optimum (known dynamics: 6.4 % below the swarm's start). A model
/// evaluated in reduced precision once made the forward differences noise and the
/// refinement find nothing; this is the guard.
#[test]
fn the_degree_8_refinement_improves_a_plan_from_the_shipped_model() {
    let (robot, _) = setup();
    let model = crate::dynamics::tests::shipped_model();
    let mut req = request(DurationSpec::Fixed(3.0));
    req.sample_period_s = None;
    req.outside_model_domain = DomainPolicy::Allow;
    req.family = PolyFamily::new(8, RestToRest::Velocity).unwrap();
    let planned = plan(&robot, &model, &req, None).unwrap();
    let refinement = planned.solver.refinement.as_ref().unwrap();
    assert!(refinement.accepted, "{refinement:?}");
    assert!(
        refinement.improvement_percent > 3.0,
        "the refinement gained {} %",
        refinement.improvement_percent
    );
}

/// A refinement result past a limit is pulled back from the anchor that keeps most of it. The
/// shipped pick-and-place cycle's last segment (from the place waypoint home, at the duration
/// its 12 s degree-8 cycle gives it), planned from the shipped model inside its data: the move
/// ends at the edge of the data fence, where the cubic has almost no room, so the pull-back
/// from the cubic alone kept 0.78 of the result and 0.13 % of its gain; from the best anchor it
/// keeps 13 %.
#[test]
fn a_refinement_past_a_fence_edge_keeps_its_gain() {
    let (robot, _) = setup();
    let model = crate::dynamics::tests::shipped_model();
    let mut req = request(DurationSpec::Fixed(3.737_500_000_000_000_3));
    req.optimizer = OptimizerSpec::default();
    req.start = vec![-0.5, 0.9, -0.2, -0.1, 0.7, -0.4];
    req.goal = vec![0.0, 0.3, -0.6, 0.0, 0.4, 0.0];
    req.sample_period_s = None;
    req.family = PolyFamily::new(8, RestToRest::Velocity).unwrap();
    let planned = plan(&robot, &model, &req, None).unwrap();
    let refinement = planned.solver.refinement.as_ref().unwrap();
    assert!(refinement.accepted, "{refinement:?}");
    assert!(
        refinement.kept_fraction < 1.0,
        "the case is a pull-back: {refinement:?}"
    );
    assert!(
        refinement.improvement_percent > 10.0,
        "the refinement gained only {} %",
        refinement.improvement_percent
    );
}

/// Two basins, at (0, 0, c) with value 0.1 and at (1, 1, c) with value 0: from the first no
/// single coordinate can move without a loss, so the coordinate polish stays, while the pair
/// grid finds the second (a point of its grid) and never makes anything worse.
#[test]
fn pair_grid_escapes_where_single_coordinates_cannot() {
    struct TwoBasins;
    impl Objective for TwoBasins {
        fn dim(&self) -> usize {
            3
        }
        fn value(&self, x: &[f64]) -> f64 {
            let d = |a: f64, b: f64| (x[0] - a).powi(2) + (x[1] - b).powi(2);
            (d(0.0, 0.0) + 0.1).min(d(1.0, 1.0)) + (x[2] - 0.4).powi(2)
        }
    }
    let start = [0.0, 0.0, 0.4];
    let (x, v, _) = polish(&TwoBasins, &start, Some(0.1), 2, true);
    assert_eq!((x.as_slice(), v), (start.as_slice(), 0.1));
    let (x, v, evals) = pair_grid(&TwoBasins, &start, 0.1);
    assert_eq!(&x[..2], &[1.0, 1.0]);
    assert_eq!(x[2], 0.4);
    assert_eq!(v, 0.0);
    assert_eq!(evals, 3 * 16);
    // Already at the optimum: nothing moves.
    let (y, w, _) = pair_grid(&TwoBasins, &x, v);
    assert_eq!((y, w), (x, v));
}

/// At the default settings (16 x 25) a 5 s move of T1 has a second basin 3.7 % above the
/// optimum where seeds 0 and 1 stalled before the pair grid (1575 J against 1519 J).
#[test]
fn default_settings_reach_the_optimum_where_the_swarm_alone_stalls() {
    let (robot, model) = setup();
    let mut req = request(DurationSpec::Fixed(5.0));
    req.optimizer = OptimizerSpec::default();
    req.sample_period_s = None;
    let optimum = polished_optimum(&robot, &model, &req);
    for seed in [0, 1] {
        req.optimizer.seed = seed;
        let planned = plan(&robot, &model, &req, None).unwrap();
        assert!(
            planned.energy_j <= optimum * 1.005,
            "seed {seed}: planned {} J vs independent optimum {optimum} J",
            planned.energy_j
        );
    }
}

fn family(degree: usize, rest: RestToRest) -> PolyFamily {
    PolyFamily::new(degree, rest).unwrap()
}

/// A degree-8 plan: exact boundary conditions, limits respected exactly, never more energy
/// than the quartic optimum it starts from (and here clearly less), N + 1 coefficients.
#[test]
fn richer_family_plan_beats_the_quartic_within_the_limits() {
    let (robot, model) = setup();
    let mut req = request(DurationSpec::Fixed(5.0));
    let quartic = plan(&robot, &model, &req, None).unwrap();
    req.family = family(8, RestToRest::Velocity);
    let rich = plan(&robot, &model, &req, None).unwrap();
    assert_eq!(rich.polynomial_degree, 8);
    assert!(rich.polynomials.iter().all(|p| p.len() == 9));
    let r = rich.solver.refinement.as_ref().unwrap();
    assert!((r.start_energy_j - quartic.energy_j).abs() < 1e-9 * quartic.energy_j);
    assert!(r.accepted, "{r:?}");
    assert!(
        rich.energy_j < 0.95 * quartic.energy_j,
        "degree 8 {} J vs quartic {} J",
        rich.energy_j,
        quartic.energy_j
    );
    // The stored document reads back as the same exact-ended trajectory.
    let traj = rich.trajectory().unwrap();
    let (mut q, mut qd, mut qdd) = (vec![0.0; 6], vec![0.0; 6], vec![0.0; 6]);
    traj.eval(0.0, &mut q, &mut qd, &mut qdd).unwrap();
    assert_eq!(q, req.start);
    assert!(qd.iter().all(|v| *v == 0.0));
    traj.eval(5.0, &mut q, &mut qd, &mut qdd).unwrap();
    assert!(qd.iter().all(|v| *v == 0.0));
    for (a, b) in q.iter().zip(&req.goal) {
        assert!((a - b).abs() < 1e-12);
    }
    // Limits: exact extrema against the ratings, and against dense sampling.
    let ratings = JointRatings::of(&robot);
    assert!(ratings.kinematics_respected(&traj));
    for (j, l) in traj.joints.iter().zip(&ratings.limits) {
        for s in 0..=2000 {
            let t = 5.0 * f64::from(s) / 2000.0;
            let (q, qd, qdd) = j.eval(t);
            assert!(q >= l.q_min - 1e-9 && q <= l.q_max + 1e-9);
            assert!(l.qd_max.is_none_or(|v| qd.abs() <= v * (1.0 + 1e-9)));
            assert!(l.qdd_max.is_none_or(|a| qdd.abs() <= a * (1.0 + 1e-9)));
        }
    }
    assert_eq!(rich.peaks.jerk.len(), 6);
    // Deterministic.
    let again = plan(&robot, &model, &req, None).unwrap();
    assert_eq!(again.polynomials, rich.polynomials);
}

/// Acceleration rest: zero end accelerations too, never worse than the quintic it starts from.
#[test]
fn acceleration_rest_pins_end_accelerations() {
    let (robot, model) = setup();
    let mut req = request(DurationSpec::Fixed(4.0));
    req.family = family(7, RestToRest::Acceleration);
    let p = plan(&robot, &model, &req, None).unwrap();
    assert_eq!(p.rest_to_rest, RestToRest::Acceleration);
    let traj = p.trajectory().unwrap();
    for j in &traj.joints {
        assert_eq!(j.velocity(0.0), 0.0);
        assert_eq!(j.acceleration(0.0), 0.0);
        assert!(j.acceleration(4.0).abs() < 1e-9);
    }
    assert!(p.energy_j <= p.baselines.quintic.assessment.energy_j * (1.0 + 1e-12));
}

/// The refinement in whitened coordinates (`planner::refine`) leaves the quintic with
/// acceleration rest: on T1 at 3 s, degree 8, known dynamics, 35 % below the quintic, where the
/// search in raw Bernstein coefficients (whose acceleration-rest shape functions peak at 1/64)
/// got 3 %.
#[test]
fn the_acceleration_rest_refinement_leaves_the_quintic() {
    let (robot, model) = setup();
    let mut req = request(DurationSpec::Fixed(3.0));
    req.sample_period_s = None;
    req.family = family(8, RestToRest::Acceleration);
    let p = plan(&robot, &model, &req, None).unwrap();
    let quintic = p.baselines.quintic.assessment.energy_j;
    assert!(
        p.energy_j < 0.8 * quintic,
        "{} J against the quintic's {quintic} J",
        p.energy_j
    );
}

#[test]
fn bad_family_settings_name_the_field() {
    let spec = |degree: Option<usize>, rest: Option<&str>| PlanSpec {
        start: vec![0.0; 6].into(),
        goal: vec![0.1; 6].into(),
        duration_s: Some(2.0),
        duration_range_s: None,
        energy_model: "paper".into(),
        regeneration: None,
        optimizer: OptimizerSpec::default(),
        sample_period_s: None,
        time_weight: 0.0,
        polynomial_degree: degree,
        rest_to_rest: rest.map(str::to_owned),
        control_period_s: None,
        outside_model_domain: None,
    };
    for (degree, rest, field) in [
        (Some(3), None, "polynomial_degree"),
        (Some(13), None, "polynomial_degree"),
        (Some(5), Some("acceleration"), "polynomial_degree"),
        (None, Some("jerk"), "rest_to_rest"),
    ] {
        let err = spec(degree, rest).to_request().unwrap_err();
        let PlanError::Invalid { field: f, reason } = &err else {
            panic!("{err:?}");
        };
        assert_eq!(f.to_string(), field, "{reason}");
    }
    let mut bad = spec(None, None);
    bad.outside_model_domain = Some("ignore".into());
    let err = bad.to_request().unwrap_err();
    assert!(
        err.to_string()
            .starts_with("outside_model_domain: unknown policy"),
        "{err}"
    );
    bad.outside_model_domain = Some("allow".into());
    assert_eq!(
        bad.to_request().unwrap().outside_model_domain,
        DomainPolicy::Allow
    );
    let ok = spec(None, Some("acceleration")).to_request().unwrap();
    assert_eq!(ok.family.degree(), 6);
    assert!(spec(None, None).to_request().unwrap().family.is_quartic());
}

/// A fixed-duration plan's baselines are computed beside its search, at the duration the
/// request implies: they must be those of the plan's own duration, whatever the family, the
/// clock rounding or the search's end, and a free duration gets them after the search.
#[test]
fn the_baselines_are_those_at_the_plans_duration() {
    let (robot, model) = setup();
    let own = JointRatings::of(&robot);
    let power = PowerModel::new(&robot, EnergyModel::Paper).unwrap();
    let mut ticked = request(DurationSpec::Fixed(3.0011));
    ticked.control_period_s = Some(0.004);
    let mut rich = request(DurationSpec::Fixed(2.5));
    rich.family = PolyFamily::new(8, RestToRest::Velocity).unwrap();
    for req in [
        request(DurationSpec::Fixed(3.0)),
        ticked,
        rich,
        request(DurationSpec::Range(2.0, 4.0)),
    ] {
        let p = plan(&robot, &model, &req, None).unwrap();
        let at = baselines(&robot, &model, &power, &req, &own, p.duration_s).unwrap();
        assert_eq!(p.baselines, at, "{:?}", req.duration);
        let saving =
            100.0 * (at.cubic.assessment.energy_j - p.energy_j) / at.cubic.assessment.energy_j;
        assert_eq!(p.saving_percent.vs_cubic, saving);
    }
}

/// The controller's clock: the duration is a whole number of ticks, the samples fall on them,
/// the last exactly at the goal at rest.
#[test]
fn control_period_rounds_the_duration_and_samples_on_ticks() {
    let (robot, model) = setup();
    let mut req = request(DurationSpec::Fixed(3.0011));
    req.sample_period_s = None;
    req.control_period_s = Some(0.004);
    let p = plan(&robot, &model, &req, None).unwrap();
    assert_eq!(p.duration_s, 751.0 * 0.004);
    let samples = p.samples.as_ref().unwrap();
    assert_eq!(samples.len(), 752);
    for (k, s) in samples.iter().enumerate() {
        assert_eq!(s.t, k as f64 * 0.004, "tick {k}");
    }
    let last = samples.last().unwrap();
    assert_eq!(last.t, p.duration_s);
    assert!(last.qd.iter().all(|v| *v == 0.0));
    for (a, b) in last.q.iter().zip(&req.goal) {
        assert!((a - b).abs() < 1e-12);
    }
    // A free duration ends on a tick too.
    req.duration = DurationSpec::Range(2.0, 4.0);
    let p = plan(&robot, &model, &req, None).unwrap();
    let ticks = p.duration_s / 0.004;
    assert!((ticks - ticks.round()).abs() < 1e-9, "{ticks}");
    // Bad periods name the field.
    for bad in [0.0, -0.004, f64::NAN, 2.0] {
        req.control_period_s = Some(bad);
        let err = plan(&robot, &model, &req, None).unwrap_err();
        assert!(err.to_string().starts_with("control_period_s"), "{err}");
    }
}

#[test]
fn sample_times_end_exactly_at_the_duration() {
    assert_eq!(sample_times(1.0, 0.25), vec![0.0, 0.25, 0.5, 0.75, 1.0]);
    assert_eq!(sample_times(1.1, 0.5), vec![0.0, 0.5, 1.0, 1.1]);
    let t = sample_times(3.004, 0.004);
    assert_eq!(t.len(), 752);
    assert_eq!(*t.last().unwrap(), 3.004);
}

/// A jerk rating is enforced exactly, in the quartic's closed-form interval and in the richer
/// family's search and check.
#[test]
fn jerk_rating_is_enforced_exactly() {
    let (robot, model) = setup();
    let req = request(DurationSpec::Fixed(4.0));
    let free = plan(&robot, &model, &req, None).unwrap();
    // Rate every joint at 60 % of the unconstrained quartic plan's peak jerk (or more where
    // the cubic needs more).
    let mut doc: serde_json::Value = serde_json::from_str(FIXTURE).unwrap();
    for (i, j) in doc["joints"].as_array_mut().unwrap().iter_mut().enumerate() {
        let delta = (req.goal[i] - req.start[i]).abs();
        let cubic_jerk = 12.0 * delta / 64.0;
        j["jerk_max"] = serde_json::json!((0.6 * free.peaks.jerk[i]).max(1.5 * cubic_jerk + 1e-6));
    }
    let rated = Robot::from_json(&doc.to_string()).unwrap();
    let model = RigidBodyModel::new(&rated).unwrap();
    let limits: Vec<f64> = rated
        .joints()
        .iter()
        .map(|j| j.limits.jerk_max.unwrap())
        .collect();
    for degree in [4, 8] {
        let mut r = req.clone();
        r.family = family(degree, RestToRest::Velocity);
        let p = plan(&rated, &model, &r, None).unwrap();
        for (i, (&peak, &lim)) in p.peaks.jerk.iter().zip(&limits).enumerate() {
            assert!(
                peak <= lim * (1.0 + 1e-9),
                "degree {degree} joint {i}: {peak} > {lim}"
            );
        }
        assert!(p.margins.jerk.iter().all(|m| m.is_some_and(|m| m >= -1e-9)));
    }
    // A bad rating names the field.
    doc["joints"][2]["jerk_max"] = serde_json::json!(-1.0);
    let err = Robot::from_json(&doc.to_string()).unwrap_err();
    assert!(err.to_string().contains("joints[2].jerk_max"), "{err}");
}

/// The known dynamics presented as a model with a domain of validity (also used by the cycle
/// tests).
pub(crate) struct WithDomain<D> {
    pub(crate) inner: RigidBodyModel,
    pub(crate) domain: D,
    /// What the model says it is away from its data.
    pub(crate) physical: bool,
}

/// A domain of validity that is a box of per-joint ranges (also used by the cycle tests).
pub(crate) struct Boxed {
    pub(crate) q: Vec<[f64; 2]>,
    pub(crate) qd: Vec<[f64; 2]>,
    pub(crate) qdd: Vec<[f64; 2]>,
}
impl crate::dynamics::Domain for Boxed {
    fn distance(&self, q: &[f64], _qd: &[f64]) -> f64 {
        q.iter()
            .zip(&self.q)
            .map(|(q, [lo, hi])| (lo - q).max(q - hi).max(0.0))
            .fold(0.0, f64::max)
    }
    fn ranges(&self) -> Option<crate::dynamics::DomainRanges<'_>> {
        Some(crate::dynamics::DomainRanges {
            q: &self.q,
            qd: &self.qd,
            qdd: &self.qdd,
        })
    }
}

impl<D: crate::dynamics::Domain> InverseDynamics for WithDomain<D> {
    fn dof(&self) -> usize {
        self.inner.dof()
    }
    fn domain(&self) -> Option<&dyn crate::dynamics::Domain> {
        Some(&self.domain)
    }
    fn physical_away_from_data(&self) -> bool {
        self.physical
    }
    fn symmetric_inertia(&self) -> bool {
        self.inner.symmetric_inertia()
    }
    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        self.inner.inverse_dynamics(q, qd, qdd, tau);
    }
}

/// A model's domain of validity: the plan says how far it leaves it.
#[test]
fn plans_report_how_far_they_leave_the_model_domain() {
    struct Bounded {
        q0_max: f64,
    }
    impl crate::dynamics::Domain for Bounded {
        fn distance(&self, q: &[f64], _qd: &[f64]) -> f64 {
            (q[0] - self.q0_max).max(0.0)
        }
    }
    let (robot, model) = setup();
    let req = request(DurationSpec::Fixed(3.0));
    assert!(
        plan(&robot, &model, &req, None)
            .unwrap()
            .model_domain
            .is_none()
    );
    // Joint 0 moves from 0 to 1.2 rad: a domain ending at 0.6 rad is left for part of it.
    let bounded = WithDomain {
        inner: model,
        domain: Bounded { q0_max: 0.6 },
        physical: true,
    };
    let d = plan(&robot, &bounded, &req, None)
        .unwrap()
        .model_domain
        .unwrap();
    assert!(d.outside);
    assert_eq!(d.policy, DomainPolicy::Allow);
    assert!(!d.within_ranges);
    assert!((d.max_distance - 0.6).abs() < 1e-3, "{d:?}");
    assert!(
        d.outside_fraction > 0.1 && d.outside_fraction < 0.9,
        "{d:?}"
    );
    let wide = WithDomain {
        domain: Bounded { q0_max: 2.0 },
        ..bounded
    };
    let d = plan(&robot, &wide, &req, None)
        .unwrap()
        .model_domain
        .unwrap();
    assert!(!d.outside && d.max_distance == 0.0 && d.outside_fraction == 0.0);
}

/// With `avoid` a plan stays inside the ranges of q, qd and qdd the model's data
/// covered, exactly; with `allow` the search may leave them; a move that cannot stay inside
/// is planned within the robot's ratings and says so. The ranges here are the box spanned by
/// start and goal, which the energy-optimal degree-8 move leaves (it swings joints past the
/// goal).
#[test]
fn plans_stay_inside_the_model_ranges_unless_allowed() {
    let (robot, model) = setup();
    let mut req = request(DurationSpec::Fixed(6.0));
    req.family = PolyFamily::new(8, RestToRest::Velocity).unwrap();
    let q: Vec<[f64; 2]> = req
        .start
        .iter()
        .zip(&req.goal)
        .map(|(a, b)| [a.min(*b), a.max(*b)])
        .collect();
    let boxed = WithDomain {
        domain: Boxed {
            qd: vec![[-10.0, 10.0]; 6],
            qdd: vec![[-10.0, 10.0]; 6],
            q: q.clone(),
        },
        inner: model,
        physical: true,
    };
    let outside = |p: &Plan| {
        let t = p.trajectory().unwrap();
        t.joints
            .iter()
            .zip(&q)
            .map(|(j, [lo, hi])| {
                let x = j.extrema(t.duration);
                (lo - x.position.min.value).max(x.position.max.value - hi)
            })
            .fold(0.0, f64::max)
    };
    // Auto is the default: a model that is physical away from its data may leave it.
    assert_eq!(req.outside_model_domain, DomainPolicy::Auto);
    let allowed = plan(&robot, &boxed, &req, None).unwrap();
    let report = allowed.model_domain.clone().unwrap();
    assert_eq!(report.policy, DomainPolicy::Allow);
    assert!(!report.within_ranges);
    // The premise: left free, the search goes outside.
    assert!(outside(&allowed) > 0.01, "{}", outside(&allowed));
    assert!(report.max_distance > 0.01, "{report:?}");
    // A black box is kept inside by default, exactly as by an explicit `avoid`.
    let black_box = WithDomain {
        physical: false,
        ..boxed
    };
    let avoided = plan(&robot, &black_box, &req, None).unwrap();
    let report = avoided.model_domain.clone().unwrap();
    assert_eq!(report.policy, DomainPolicy::Avoid);
    assert!(report.within_ranges);
    // The same tolerance as the robot's own position limits (1e-9, relative).
    assert!(outside(&avoided) <= 1e-8, "{}", outside(&avoided));
    req.outside_model_domain = DomainPolicy::Avoid;
    let boxed = WithDomain {
        physical: true,
        ..black_box
    };
    let explicit = plan(&robot, &boxed, &req, None).unwrap();
    assert_eq!(explicit.polynomials, avoided.polynomials);
    assert_eq!(explicit.model_domain, avoided.model_domain);
    // `allow` lets the black box leave.
    req.outside_model_domain = DomainPolicy::Allow;
    let black_box = WithDomain {
        physical: false,
        ..boxed
    };
    let left = plan(&robot, &black_box, &req, None).unwrap();
    assert_eq!(
        left.model_domain.as_ref().unwrap().policy,
        DomainPolicy::Allow
    );
    assert_eq!(left.polynomials, allowed.polynomials);
    req.outside_model_domain = DomainPolicy::Avoid;
    let boxed = WithDomain {
        physical: true,
        ..black_box
    };
    // The controller's baselines keep the robot's own ratings.
    assert_eq!(avoided.baselines.trapezoid, allowed.baselines.trapezoid);
    // Data that never moved a joint faster than 0.01 rad/s cannot hold this move: it is planned
    // within the robot's ratings and says so.
    let slow = WithDomain {
        domain: Boxed {
            qd: vec![[-0.01, 0.01]; 6],
            ..boxed.domain
        },
        ..boxed
    };
    let fallback = plan(&robot, &slow, &req, None).unwrap();
    assert!(!fallback.model_domain.unwrap().within_ranges);
    assert!(fallback.margins.position.iter().all(|m| *m >= -1e-9));
}

/// A goal taught as a configuration whose pose has several inverse-kinematics branches inside
/// the limits (the README's `jouleplan ik` example).
const TAUGHT: [f64; 6] = [0.36, 0.33, 0.36, -1.08, 0.01, 2.79];

fn pose_task(duration: DurationSpec) -> (Robot, RigidBodyModel, PlanTask) {
    let (robot, model) = setup();
    let pose = crate::kinematics::fk(&robot, &TAUGHT).unwrap().to_spec();
    let mut req = request(duration);
    req.sample_period_s = None;
    req.goal = Vec::new();
    let task = PlanTask {
        start: Target::Joints(req.start.clone()),
        goal: Target::Pose(pose),
        request: req,
    };
    (robot, model, task)
}

#[test]
fn a_pose_goal_is_planned_on_every_branch_and_the_least_energy_one_returned() {
    let (robot, model, task) = pose_task(DurationSpec::Fixed(3.0));
    let planned = plan_task(&robot, &model, &task, None).unwrap();
    let report = planned.branches.as_ref().unwrap();
    assert!(report.compared.len() >= 2, "{report:?}");
    assert_eq!(report.goal_solutions, Some(report.compared.len()));
    assert_eq!(report.start_solutions, None);
    assert_eq!(report.skipped_pairs, 0);
    // Nearest first, every start the given one, the taught configuration among the goals.
    for w in report.compared.windows(2) {
        assert!(w[0].distance_rad <= w[1].distance_rad);
    }
    assert!(
        report
            .compared
            .iter()
            .all(|b| b.start == task.request.start)
    );
    assert!(report.compared.iter().any(|b| {
        b.goal
            .iter()
            .zip(&TAUGHT)
            .all(|(a, t)| (a - t).abs() < 1e-6)
    }));
    // Chosen by energy: the least of the feasible branches, and the plan is that branch's.
    let chosen = &report.compared[report.chosen];
    assert!(chosen.feasible);
    assert_eq!(chosen.energy_j, Some(planned.energy_j));
    for b in report.compared.iter().filter(|b| b.feasible) {
        assert!(planned.energy_j <= b.energy_j.unwrap(), "{report:?}");
    }
    // Each feasible branch's energy is what planning that configuration directly gives.
    for b in report.compared.iter().filter(|b| b.feasible) {
        let mut direct = task.request.clone();
        direct.goal = b.goal.clone();
        let p = plan(&robot, &model, &direct, None).unwrap();
        assert_eq!(Some(p.energy_j), b.energy_j);
    }
    // The plan ends at the pose: forward kinematics of its final configuration.
    let traj = planned.trajectory().unwrap();
    let (mut q, mut qd, mut qdd) = (vec![0.0; 6], vec![0.0; 6], vec![0.0; 6]);
    traj.eval(traj.duration, &mut q, &mut qd, &mut qdd).unwrap();
    let Target::Pose(spec) = &task.goal else {
        unreachable!()
    };
    let want = crate::kinematics::Pose::from_spec(spec, &FieldPath::root()).unwrap();
    let got = crate::kinematics::fk(&robot, &q).unwrap();
    assert!(
        got.position_error(&want) < 1e-9,
        "{}",
        got.position_error(&want)
    );
    assert!(got.orientation_error(&want) < 1e-9);
    assert!(qd.iter().all(|v| v.abs() < 1e-9));
}

#[test]
fn branch_choice_is_deterministic_and_pose_to_pose_compares_pairs() {
    let (robot, model, mut task) = pose_task(DurationSpec::Fixed(3.0));
    let strip = |mut p: Plan| {
        p.solver.solve_time_s = 0.0;
        if let Some(b) = p.branches.as_mut() {
            b.solve_time_s = 0.0;
        }
        p
    };
    let a = strip(plan_task(&robot, &model, &task, None).unwrap());
    let b = strip(plan_task(&robot, &model, &task, None).unwrap());
    assert_eq!(a, b);
    // Both ends poses: every pair of branches, nearest first, at most MAX_BRANCH_PAIRS.
    let start_pose = crate::kinematics::fk(&robot, &task.request.start)
        .unwrap()
        .to_spec();
    task.start = Target::Pose(start_pose);
    task.request.start = Vec::new();
    let p = plan_task(&robot, &model, &task, None).unwrap();
    let report = p.branches.as_ref().unwrap();
    let pairs = report.start_solutions.unwrap() * report.goal_solutions.unwrap();
    assert_eq!(
        report.compared.len() + report.skipped_pairs,
        pairs,
        "{report:?}"
    );
    assert!(report.compared.len() <= MAX_BRANCH_PAIRS);
    assert!(
        p.energy_j <= a.energy_j + 1e-9,
        "more starts cannot cost more"
    );
}

#[test]
fn an_unreachable_or_bad_pose_names_the_field() {
    let (robot, model, mut task) = pose_task(DurationSpec::Fixed(3.0));
    let far = crate::kinematics::PoseSpec {
        position_m: [4.0, 0.0, 0.0],
        quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
    };
    task.goal = Target::Pose(far);
    match plan_task(&robot, &model, &task, None) {
        Err(PlanError::Unreachable {
            field, distance_m, ..
        }) => {
            assert_eq!(field, FieldPath::key("goal"));
            assert!(distance_m > 1.0, "{distance_m}");
        }
        other => panic!("{other:?}"),
    }
    task.goal = Target::Pose(crate::kinematics::PoseSpec {
        position_m: [0.9, 0.0, 0.0],
        quaternion_wxyz: [2.0, 0.0, 0.0, 0.0],
    });
    match plan_task(&robot, &model, &task, None) {
        Err(PlanError::Invalid { field, .. }) => {
            assert_eq!(field, FieldPath::key("goal").at("quaternion_wxyz"));
        }
        other => panic!("{other:?}"),
    }
    // No branch feasible: infeasible, with every branch's reason.
    let (robot, model, mut task) = pose_task(DurationSpec::Fixed(0.2));
    task.request.optimizer.iterations = 2;
    match plan_task(&robot, &model, &task, None) {
        Err(PlanError::Infeasible {
            reason,
            shortest_duration_s,
        }) => {
            assert!(reason.contains("branch 0"), "{reason}");
            assert!(shortest_duration_s.unwrap() > 0.2);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn plan_documents_take_joint_vectors_or_poses() {
    let doc = |goal: serde_json::Value| {
        serde_json::from_value::<PlanSpec>(serde_json::json!({
            "start": [0.0, 0.2, -0.8, -0.5, 0.3, -1.0], "goal": goal, "duration_s": 3.0
        }))
    };
    let joints = doc(serde_json::json!([1.2, 1.0, 0.0, 0.6, 1.2, 1.5])).unwrap();
    assert_eq!(
        joints.goal,
        Target::Joints(vec![1.2, 1.0, 0.0, 0.6, 1.2, 1.5])
    );
    assert_eq!(joints.to_request().unwrap().goal.len(), 6);
    let pose = doc(serde_json::json!({
        "position_m": [0.9, 0.3, 0.4], "quaternion_wxyz": [0.5, 0.5, 0.5, 0.5]
    }))
    .unwrap();
    assert!(pose.goal.is_pose());
    match pose.to_request() {
        Err(PlanError::Invalid { field, .. }) => assert_eq!(field, FieldPath::key("goal")),
        other => panic!("{other:?}"),
    }
    let task = pose.to_task().unwrap();
    assert!(task.request.goal.is_empty() && task.goal.is_pose());
    // Round trip of both forms.
    let text = serde_json::to_string(&pose).unwrap();
    assert_eq!(serde_json::from_str::<PlanSpec>(&text).unwrap(), pose);
    // Anything else: a message that says what is expected.
    let err = doc(serde_json::json!("home")).unwrap_err().to_string();
    assert!(
        err.contains("joint vector") && err.contains("pose"),
        "{err}"
    );
    let err = doc(serde_json::json!({"position_m": [0.9, 0.3]}))
        .unwrap_err()
        .to_string();
    assert!(err.contains("3"), "{err}");
    let err = doc(serde_json::json!({"position_m": [0.9, 0.3, 0.4]}))
        .unwrap_err()
        .to_string();
    assert!(err.contains("quaternion_wxyz"), "{err}");
}

#[test]
fn a_document_with_more_output_samples_than_max_samples_is_invalid_before_planning() {
    let spec = |extra: serde_json::Value| -> PlanSpec {
        let mut doc = serde_json::json!({
            "start": [0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
            "goal": [1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
        });
        if let (Some(d), serde_json::Value::Object(e)) = (doc.as_object_mut(), extra) {
            d.extend(e);
        }
        serde_json::from_value(doc).unwrap()
    };
    let field = |extra| match spec(extra).to_task() {
        Err(PlanError::Invalid { field, reason }) => {
            assert!(reason.contains(&MAX_SAMPLES.to_string()), "{reason}");
            field.to_string()
        }
        other => panic!("{other:?}"),
    };
    // 2 s at twice the bound's rate; the sample period counts, else the control period.
    let fine = 2.0 / (MAX_SAMPLES as f64 * 2.0);
    let fixed = |extra: serde_json::Value| {
        let mut e = serde_json::json!({"duration_s": 2.0});
        if let (Some(d), serde_json::Value::Object(x)) = (e.as_object_mut(), extra) {
            d.extend(x);
        }
        e
    };
    assert_eq!(
        field(fixed(serde_json::json!({"sample_period_s": fine}))),
        "sample_period_s"
    );
    assert_eq!(
        field(fixed(serde_json::json!({"control_period_s": fine}))),
        "control_period_s"
    );
    assert_eq!(
        field(fixed(
            serde_json::json!({"sample_period_s": fine, "control_period_s": 0.5})
        )),
        "sample_period_s"
    );
    // A range counts with its longest duration (2 s would be within the bound, 4 s is not).
    let period = 3.0 / MAX_SAMPLES as f64;
    let range = serde_json::json!({"duration_range_s": [0.5, 4.0], "sample_period_s": period});
    assert_eq!(field(range), "sample_period_s");
    // Just under the bound is accepted, and a sample period overrides a fine control period.
    let under = 2.0 / MAX_SAMPLES as f64 * 1.001;
    let ok = |extra| spec(fixed(extra)).to_task().is_ok();
    assert!(ok(serde_json::json!({"sample_period_s": under})));
    assert!(ok(
        serde_json::json!({"sample_period_s": 0.5, "control_period_s": fine})
    ));
}

/// The shape objective's kinematic penalty is memoised per joint within a batch: a
/// forward-difference batch (the base, then each coordinate moved in turn) gets exactly the
/// values of its candidates evaluated one by one, with the limits binding.
#[test]
fn a_shape_batch_equals_its_candidates_one_by_one() {
    use super::objective::{Integrand, ShapeObjective, Smoothing};
    use crate::energy::Quadrature;
    use crate::optim::Objective;
    let (robot, model) = setup();
    let power = PowerModel::new(&robot, EnergyModel::Paper).unwrap();
    let ratings = JointRatings::of(&robot);
    let tau_max: Vec<Option<f64>> = robot.joints().iter().map(|j| j.limits.tau_max).collect();
    let req = request(DurationSpec::Fixed(2.5));
    let family = family(8, RestToRest::Velocity);
    let make = |penalty: f64| {
        ShapeObjective::new(
            Integrand {
                dynamics: &model,
                power: &power,
                tau_max: &tau_max,
                time_weight: 0.0,
                quad: Quadrature::composite(6, 2),
                smooth: Some(Smoothing {
                    power_eps: vec![1.0; 6],
                    penalty: 1e4,
                }),
            },
            family,
            &req.start,
            &req.goal,
            &ratings.limits,
            2.5,
            penalty,
        )
    };
    let objective = make(1e4);
    let dim = objective.dim();
    // Large shapes: the position, speed and acceleration limits bind at many phases.
    let base: Vec<f64> = (0..dim).map(|k| 30.0 * ((k as f64) * 0.7).sin()).collect();
    let mut batch = base.clone();
    for k in 0..dim {
        let mut x = base.clone();
        x[k] += 1e-3 * (1.0 + x[k].abs());
        batch.extend(x);
    }
    let mut values = vec![0.0; dim + 1];
    objective.values(&batch, &mut values);
    let one_by_one: Vec<f64> = batch.chunks(dim).map(|x| objective.value(x)).collect();
    assert_eq!(values, one_by_one);
    // The kinematic penalty is part of these values: the base leaves the limits.
    let unpenalised = make(0.0).value(&base);
    assert!(values[0] > unpenalised + 1.0, "{} {unpenalised}", values[0]);
}

/// A model's torques with no structure declared: `d tau / d qdd` not known to be symmetric.
struct General<'a>(&'a dyn InverseDynamics);

impl InverseDynamics for General<'_> {
    fn dof(&self) -> usize {
        self.0.dof()
    }
    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        self.0.inverse_dynamics(q, qd, qdd, tau);
    }
}

/// The shape search's gradient by the chain rule through the states at the nodes (both ways
/// of getting the acceleration derivatives: one difference along the torque gradient for a
/// symmetric inertia, one per joint otherwise) is as close to the central-difference gradient
/// as the whole forward differences are, with the torque ratings binding (set low), the
/// kinematic limits free (small shapes) and binding at many phases (large ones). Measured: 1e-8
/// to 6e-8 of the gradient's largest entry off (the whole differences 4e-8 to 1.6e-6; the
/// chain rule 2e-6 with the state step at 1e-6).
#[test]
fn the_shape_gradient_by_the_chain_rule_matches_central_differences() {
    use super::objective::{Integrand, ShapeObjective, Smoothing};
    use crate::energy::Quadrature;
    use crate::optim::Objective;
    use crate::optim::problem::{central_differences, forward_differences, gradient_error};
    let (robot, model) = setup();
    let general = General(&model);
    assert!(model.symmetric_inertia() && !general.symmetric_inertia());
    let ratings = JointRatings::of(&robot);
    // Low torque ratings: the excess penalty is part of the gradient.
    let tau_max: Vec<Option<f64>> = robot
        .joints()
        .iter()
        .map(|j| j.limits.tau_max.map(|t| 0.3 * t))
        .collect();
    let req = request(DurationSpec::Fixed(2.5));
    let family = family(8, RestToRest::Velocity);
    for energy_model in [EnergyModel::Paper, EnergyModel::Mechanical] {
        let power = PowerModel::new(&robot, energy_model).unwrap();
        for dynamics in [&model as &dyn InverseDynamics, &general] {
            let objective = ShapeObjective::new(
                Integrand {
                    dynamics,
                    power: &power,
                    tau_max: &tau_max,
                    time_weight: 0.0,
                    quad: Quadrature::composite(6, 2),
                    smooth: Some(Smoothing {
                        power_eps: vec![1.0; 6],
                        penalty: 1e3,
                    }),
                },
                family,
                &req.start,
                &req.goal,
                &ratings.limits,
                2.5,
                1e4,
            );
            let dim = objective.dim();
            for size in [0.05, 3.0, 30.0] {
                let x: Vec<f64> = (0..dim).map(|k| size * ((k as f64) * 0.7).sin()).collect();
                let fx = objective.value(&x);
                let h: Vec<f64> = x.iter().map(|v| 1e-6 * (1.0 + v.abs())).collect();
                let (mut chain, mut whole) = (vec![0.0; dim], vec![0.0; dim]);
                let cost = objective.forward_gradient(&x, fx, &h, &mut chain);
                assert!(
                    cost < dim as u64,
                    "{cost} evaluations for {dim} coordinates"
                );
                forward_differences(&objective, &x, fx, &h, &mut whole);
                let (central, scale) = central_differences(&objective, &x, 1e-4);
                let (e_chain, e_whole) = (
                    gradient_error(&chain, &central, scale),
                    gradient_error(&whole, &central, scale),
                );
                assert!(scale > 1.0, "a gradient to compare: {scale}");
                assert!(
                    e_chain < 2e-7 && e_chain < 3.0 * e_whole.max(1e-8),
                    "{energy_model:?}, symmetric {}, size {size}: chain rule {e_chain:e}, \
                     whole differences {e_whole:e} off the central differences",
                    dynamics.symmetric_inertia()
                );
            }
        }
    }
}

#[test]
fn torque_peaks_are_found_between_the_nodes() {
    let (robot, model) = setup();
    let power = PowerModel::new(&robot, EnergyModel::Paper).unwrap();
    let q0 = [0.0, 0.2, -0.8, -0.5, 0.3, -1.0];
    let q1 = [1.2, 1.0, 0.0, 0.6, 1.2, 1.5];
    let tf = 2.0;
    // A quartic that leans on its acceleration: most torque peaks lie inside the motion; one
    // joint's is just after the start, where friction sets in.
    let traj = leaning_quartic(&q0, &q1, tf, 4.5);
    let assessed = assess(&robot, &model, &power, &traj).unwrap().peaks.tau;
    // The check before: the reporting nodes and both end points.
    let nodes = energy::energy(&traj, &model, &power, &Quadrature::reporting(&traj))
        .unwrap()
        .peak_tau;
    let ends = energy::States::along(&traj, &model, &[0.0, tf]);
    // The reference: 40 001 evenly spaced times and the limits just inside both ends.
    let m = 40_003;
    let mut times: Vec<f64> = (0..m - 2).map(|s| tf * s as f64 / (m - 3) as f64).collect();
    times.extend([1e-12 * tf, tf * (1.0 - 1e-12)]);
    let dense = energy::States::along(&traj, &model, &times);
    let (mut worst_assessed, mut worst_before) = (0.0f64, 0.0f64);
    for i in 0..6 {
        let top = |tau: &[f64]| tau.iter().fold(0.0f64, |a, t| a.max(t.abs()));
        let reference = top(&dense.tau[i * m..(i + 1) * m]);
        let before = nodes[i].max(top(&ends.tau[i * 2..(i + 1) * 2]));
        worst_assessed = worst_assessed.max((assessed[i] - reference).abs() / reference);
        worst_before = worst_before.max((reference - before) / reference);
    }
    assert!(worst_assessed < 1e-8, "{worst_assessed}");
    assert!(
        worst_before > 1e3 * worst_assessed,
        "{worst_before} {worst_assessed}"
    );
}

/// The data fence takes in a point outside the data with a margin of `POINT_MARGIN` of the
/// data's range beyond it (so a motion resting there is not on a knife edge), leaves a point
/// inside the data as it is, and never reaches past the robot's own limits.
#[test]
fn the_data_fence_takes_in_outside_points_with_a_margin() {
    let (robot, _) = setup();
    let own = JointRatings::of(&robot);
    let n = own.limits.len();
    let mut q = vec![[-0.2, 0.4]; n];
    q[5] = [own.limits[5].q_min, 0.4];
    let qd = vec![[-1.0, 1.0]; n];
    let qdd = vec![[-5.0, 5.0]; n];
    let ranges = crate::dynamics::DomainRanges {
        q: &q,
        qd: &qd,
        qdd: &qdd,
    };
    let mut start = vec![0.0; n];
    let mut goal = vec![0.1; n];
    start[0] = -0.3; // below the data
    goal[1] = 0.5; // above it
    start[5] = own.limits[5].q_min; // on the robot's own limit and the data's edge
    let fenced = own.within(&ranges, &start, &goal);
    let margin = POINT_MARGIN * 0.6;
    assert_eq!(fenced.limits[0].q_min, -0.3 - margin);
    assert_eq!(fenced.limits[0].q_max, 0.4);
    assert_eq!(fenced.limits[1].q_max, 0.5 + margin);
    assert_eq!(fenced.limits[2].q_min, -0.2);
    assert_eq!(fenced.limits[2].q_max, 0.4);
    assert_eq!(fenced.limits[5].q_min, own.limits[5].q_min);
    assert_eq!(
        fenced.limits[3].qd_max,
        Some(1.0f64.min(own.limits[3].qd_max.unwrap_or(1.0)))
    );
}
