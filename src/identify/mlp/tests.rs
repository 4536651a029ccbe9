use super::*;
use crate::identify::tests::synthetic;
use crate::identify::{Errors, Metrics, SampleSet, Split};
use crate::robot::Robot;

const FIXTURE: &str = include_str!("../../../fixtures/robots/food-robot-6dof.json");

fn no_observer(_: MlpProgress) -> ControlFlow<()> {
    ControlFlow::Continue(())
}

/// `tau = sin(q) + 0.1 qd` on one joint.
fn toy(count: usize, seed: u64) -> SampleSet {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut set = SampleSet {
        dof: 1,
        ..SampleSet::default()
    };
    for _ in 0..count {
        let q = rng.random_range(-3.0..3.0);
        let qd = rng.random_range(-2.0..2.0);
        set.q.push(q);
        set.qd.push(qd);
        set.qdd.push(rng.random_range(-5.0..5.0));
        set.tau.push(f64::sin(q) + 0.1 * qd);
    }
    set
}

fn small(epochs: usize) -> MlpSettings {
    MlpSettings {
        hidden: vec![16, 16],
        learning_rate: 1e-2,
        batch_size: 32,
        epochs,
        patience: None,
        seed: 5,
        ..MlpSettings::default_preset()
    }
}

#[test]
fn learns_a_smooth_function() {
    let data = toy(500, 1);
    let split = Split::new(&data.view(), 2).unwrap();
    let mut epochs_seen = 0;
    let model = fit(
        &split.train.view(),
        &split.validation.view(),
        &small(300),
        &mut |p| {
            epochs_seen = p.epoch;
            assert!(p.train_loss.is_finite() && p.validation_rmse.is_finite());
            ControlFlow::Continue(())
        },
    )
    .unwrap();
    assert_eq!(epochs_seen, 300);
    let e = Errors::of(&model, &split.test.view());
    assert!(
        e.rmse < 0.01,
        "test RMSE {} of a unit-amplitude sine",
        e.rmse
    );
    let mut tau = [0.0];
    model.inverse_dynamics(&[1.0], &[0.5], &[0.0], &mut tau);
    assert!((tau[0] - (1f64.sin() + 0.05)).abs() < 0.05, "{tau:?}");
}

fn param_mut(net: &mut Net, layer: usize, which: usize, k: usize) -> &mut f64 {
    let l = &mut net.layers[layer];
    if which == 0 {
        &mut l.w.as_mut_slice()[k]
    } else {
        &mut l.b.as_mut_slice()[k]
    }
}

#[test]
fn backprop_matches_finite_differences() {
    let sizes = [6, 5, 4, 2];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut net = Net::init(&sizes, Activation::Tanh, &mut rng);
    for layer in &mut net.layers {
        layer.b.apply(|b| *b = rng.random_range(-0.5..0.5));
    }
    let batch = 7;
    let mut ws = Workspace::new(&sizes, batch);
    ws.acts[0].apply(|v| *v = rng.random_range(-2.0..2.0));
    let y = DMatrix::from_fn(2, batch, |_, _| rng.random_range(-1.0..1.0));
    let x0 = ws.acts[0].clone();
    let mut grad = net.zeros_like();
    net.forward(&mut ws);
    net.backward(&mut ws, &y, &mut grad);
    let loss = |net: &Net| {
        let mut ws = Workspace::new(&sizes, batch);
        ws.acts[0].copy_from(&x0);
        net.forward(&mut ws);
        net.backward(&mut ws, &y, &mut net.zeros_like())
    };
    let h = 1e-6;
    let mut checked = 0;
    for l in 0..net.layers.len() {
        for which in 0..2 {
            let count = if which == 0 {
                net.layers[l].w.len()
            } else {
                net.layers[l].b.len()
            };
            for k in 0..count {
                let mut plus = net.clone();
                let mut minus = net.clone();
                *param_mut(&mut plus, l, which, k) += h;
                *param_mut(&mut minus, l, which, k) -= h;
                let numeric = (loss(&plus) - loss(&minus)) / (2.0 * h);
                let analytic = if which == 0 {
                    grad.layers[l].w.as_slice()[k]
                } else {
                    grad.layers[l].b.as_slice()[k]
                };
                assert!(
                    (numeric - analytic).abs() < 1e-8 * (1.0 + analytic.abs()),
                    "layer {l} {} {k}: numeric {numeric} analytic {analytic}",
                    if which == 0 { "weight" } else { "bias" }
                );
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 6 * 5 + 5 + 5 * 4 + 4 + 4 * 2 + 2);
}

#[test]
fn same_seed_gives_identical_weights_and_json_round_trips() {
    let data = toy(200, 4);
    let split = Split::new(&data.view(), 5).unwrap();
    let (train, val) = (split.train.view(), split.validation.view());
    let settings = small(20);
    let a = fit(&train, &val, &settings, &mut no_observer).unwrap();
    let b = fit(&train, &val, &settings, &mut no_observer).unwrap();
    let bits = |m: &MlpModel| -> Vec<u64> {
        m.params()
            .weights
            .iter()
            .flatten()
            .map(|w| w.to_bits())
            .collect()
    };
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(a, b);
    let c = fit(
        &train,
        &val,
        &MlpSettings {
            seed: 6,
            ..settings
        },
        &mut no_observer,
    )
    .unwrap();
    assert_ne!(bits(&a), bits(&c));

    let text = serde_json::to_string(&a).unwrap();
    let back: MlpModel = serde_json::from_str(&text).unwrap();
    assert_eq!(back, a);
    assert_eq!(serde_json::to_string(&back).unwrap(), text);
    let (mut ta, mut tb) = ([0.0], [0.0]);
    a.inverse_dynamics(&[0.3], &[-0.2], &[1.0], &mut ta);
    back.inverse_dynamics(&[0.3], &[-0.2], &[1.0], &mut tb);
    assert_eq!(ta[0].to_bits(), tb[0].to_bits());
}

#[test]
fn loading_validates_the_parameters() {
    let data = toy(50, 6);
    let split = Split::new(&data.view(), 7).unwrap();
    let model = fit(
        &split.train.view(),
        &split.validation.view(),
        &small(2),
        &mut no_observer,
    )
    .unwrap();
    let good = model.params().clone();
    assert!(MlpModel::try_from(good.clone()).is_ok());
    let mut bad = good.clone();
    bad.weights[1].pop();
    assert!(MlpModel::try_from(bad).is_err());
    let mut bad = good.clone();
    bad.biases[0][0] = f64::NAN;
    assert!(MlpModel::try_from(bad).is_err());
    let mut bad = good.clone();
    bad.output_std[0] = 0.0;
    assert!(MlpModel::try_from(bad).is_err());
    let mut bad = good.clone();
    bad.layer_sizes[0] = 4;
    assert!(MlpModel::try_from(bad).is_err());
    let mut value = serde_json::to_value(&model).unwrap();
    value["layer_sizes"][1] = serde_json::json!(17);
    assert!(serde_json::from_value::<MlpModel>(value).is_err());
}

#[test]
fn settings_are_validated_by_name() {
    let name_of = |s: MlpSettings| match s.validate() {
        Err(IdentifyError::InvalidSetting { name, .. }) => name,
        other => panic!("{other:?}"),
    };
    assert!(MlpSettings::default_preset().validate().is_ok());
    assert!(MlpSettings::paper_preset().validate().is_ok());
    let d = MlpSettings::default_preset;
    assert_eq!(
        name_of(MlpSettings {
            hidden: vec![],
            ..d()
        }),
        "hidden"
    );
    assert_eq!(
        name_of(MlpSettings {
            hidden: vec![64, 0],
            ..d()
        }),
        "hidden"
    );
    assert_eq!(
        name_of(MlpSettings {
            hidden: vec![MAX_WIDTH + 1],
            ..d()
        }),
        "hidden"
    );
    assert_eq!(
        name_of(MlpSettings {
            learning_rate: 0.0,
            ..d()
        }),
        "learning_rate"
    );
    assert_eq!(name_of(MlpSettings { beta2: 1.0, ..d() }), "beta2");
    assert_eq!(
        name_of(MlpSettings {
            epsilon: f64::NAN,
            ..d()
        }),
        "epsilon"
    );
    assert_eq!(name_of(MlpSettings { epochs: 0, ..d() }), "epochs");
    assert_eq!(
        name_of(MlpSettings {
            batch_size: 0,
            ..d()
        }),
        "batch_size"
    );
    assert_eq!(
        name_of(MlpSettings {
            weight_decay: -1.0,
            ..d()
        }),
        "weight_decay"
    );
    // A patience of 0 means no early stop, as for the RBF methods.
    assert!(
        MlpSettings {
            patience: Some(0),
            ..d()
        }
        .validate()
        .is_ok()
    );
    assert_eq!(
        name_of(MlpSettings {
            time_budget: Some(Duration::ZERO),
            ..d()
        }),
        "time_budget"
    );
}

#[test]
fn observer_can_cancel_and_patience_stops() {
    let data = toy(100, 8);
    let split = Split::new(&data.view(), 9).unwrap();
    let (train, val) = (split.train.view(), split.validation.view());
    let mut calls = 0;
    let result = fit(&train, &val, &small(50), &mut |p| {
        calls += 1;
        if p.epoch == 3 {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    });
    assert_eq!(result, Err(IdentifyError::Cancelled));
    assert_eq!(calls, 3);

    // A learning rate far too large stalls quickly: patience ends it, and the model
    // returned is the best epoch's.
    let mut last = None;
    let settings = MlpSettings {
        patience: Some(2),
        learning_rate: 1.0,
        ..small(200)
    };
    let model = fit(&train, &val, &settings, &mut |p| {
        last = Some(p);
        ControlFlow::Continue(())
    })
    .unwrap();
    let last = last.unwrap();
    assert!(
        last.epoch < 200 && last.epoch - last.best_epoch == 2,
        "{last:?}"
    );
    let e = Errors::of(&model, &val);
    assert!((e.rmse - last.best_validation_rmse).abs() < 1e-9 * (1.0 + e.rmse));
}

#[test]
fn batch_prediction_matches_single_calls() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, 60, 10);
    let split = Split::new(&data.view(), 11).unwrap();
    let model = fit(
        &split.train.view(),
        &split.validation.view(),
        &MlpSettings {
            epochs: 3,
            ..MlpSettings::default_preset()
        },
        &mut no_observer,
    )
    .unwrap();
    let view = data.view();
    let rows = view.len();
    let x = input_matrix(&view);
    let mut out = vec![0.0; rows * 6];
    model.predict_batch(x.as_slice(), &mut out).unwrap();
    let mut tau = [0.0; 6];
    for s in 0..rows {
        let (q, qd, qdd, _) = view.row(s);
        model.inverse_dynamics(q, qd, qdd, &mut tau);
        for j in 0..6 {
            let b = out[s * 6 + j];
            assert!((tau[j] - b).abs() < 1e-12 * (1.0 + b.abs()), "{s} {j}");
        }
    }
    assert!(model.predict_batch(&x.as_slice()[1..], &mut out).is_err());
    assert!(model.predict_batch(x.as_slice(), &mut out[1..]).is_err());
}

#[test]
fn identifies_the_six_joint_robot() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, 1000, 12);
    let split = Split::new(&data.view(), 13).unwrap();
    // A small budget: the presets reach 0.12 to 0.15 on 2000 samples.
    let settings = MlpSettings {
        epochs: 250,
        learning_rate: 2e-3,
        weight_decay: 0.1,
        patience: None,
        ..MlpSettings::default_preset()
    };
    let model = fit(
        &split.train.view(),
        &split.validation.view(),
        &settings,
        &mut no_observer,
    )
    .unwrap();
    let e = Errors::of(&model, &split.test.view());
    // Measured: 0.24 (validation 0.20, training 0.09).
    assert!(
        e.relative.unwrap() < 0.3,
        "relative test error {:?}",
        e.relative
    );
    assert!(e.rmse_per_joint.iter().all(|r| r.is_finite()));
}

/// The default preset on the paper's 2000 samples (0.8 / 0.1 / 0.1): run in release with
/// `cargo test --release --lib identify::mlp::tests::measure -- --ignored --nocapture`.
#[test]
#[ignore]
fn measure_default_preset() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, 2000, 21);
    let split = Split::new(&data.view(), 22).unwrap();
    for (name, settings) in [
        ("default", MlpSettings::default_preset()),
        ("paper", MlpSettings::paper_preset()),
    ] {
        if std::env::var("MLP_PRESET").is_ok_and(|p| p != name) {
            continue;
        }
        let mut last = None;
        let start = Instant::now();
        let model = fit(
            &split.train.view(),
            &split.validation.view(),
            &settings,
            &mut |p| {
                last = Some(p);
                ControlFlow::Continue(())
            },
        )
        .unwrap();
        let m = Metrics::of(&model, &split, start.elapsed().as_secs_f64());
        let last = last.unwrap();
        println!(
            "{name}: {} epochs (best {}), {:.2} s\n  RMSE N*m  train {:.4}  validation {:.4}  test {:.4}\n  relative  train {:.4}  validation {:.4}  test {:.4}",
            last.epoch,
            last.best_epoch,
            m.training_time_s,
            m.train.rmse,
            m.validation.rmse,
            m.test.rmse,
            m.train.relative.unwrap_or(f64::NAN),
            m.validation.relative.unwrap_or(f64::NAN),
            m.test.relative.unwrap_or(f64::NAN)
        );
    }
}
