use jouleplan::dynamics::RigidBodyModel;
use jouleplan::energy::EnergyModel;
use jouleplan::planner::*;
use jouleplan::robot::Robot;
fn main() {
    let robot =
        Robot::from_json(&std::fs::read_to_string("fixtures/robots/food-robot-6dof.json").unwrap())
            .unwrap();
    let model = RigidBodyModel::new(&robot).unwrap();
    for (q, t) in [(16, 25), (200, 400)] {
        for seed in 0..2 {
            let req = PlanRequest {
                start: vec![0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
                goal: vec![1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
                duration: DurationSpec::Fixed(3.0),
                energy_model: EnergyModel::Paper,
                optimizer: OptimizerSpec {
                    population: q,
                    iterations: t,
                    seed,
                    ..OptimizerSpec::default()
                },
                sample_period_s: None,
                time_weight: 0.0,
            };
            let p = plan(&robot, &model, &req, None).unwrap();
            let k: Vec<f64> = p.polynomials.iter().map(|c| c[2]).collect();
            println!(
                "Q {q} T {t} seed {seed}: E {:.3} J  cubic {:.3}  time {:.4}s  k {:?} hist0 {:.1} last {:.3}",
                p.energy_j,
                p.baselines.cubic.assessment.energy_j,
                p.solver.solve_time_s,
                k.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>(),
                p.solver.history[0],
                p.solver.history.last().unwrap()
            );
        }
    }
}
