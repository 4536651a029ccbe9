//! Agreement of every path of the evaluation in every form of (8): the batch on any length and
//! block position, the single state (the batch of one), the portable kernels, `M^(q)` and
//! batches with velocity rows,
//! against the independent [`reference`](super::reference); and the shipped model's
//! predictions against those it gave before the evaluation became one.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{fixture, reference};
use crate::dynamics::{InverseDynamics, StateBatch, VelocityRows};
use crate::identify::rbf::eval::CHUNK;
use crate::identify::rbf::gemm::Kernels;
use crate::identify::rbf::{
    Accuracy, Coriolis, Gravity, HiddenLayer, RbfModel, RbfParams, tri_len,
};

/// Random states in joint-major layout, some velocities exactly zero (friction's sign).
fn states(n: usize, len: usize, seed: u64) -> [Vec<f64>; 3] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v = || -> Vec<f64> { (0..n * len).map(|_| rng.random_range(-2.0..2.0)).collect() };
    let (q, mut qd, qdd) = (v(), v(), v());
    for s in (0..len).step_by(7) {
        qd[s] = 0.0;
    }
    [q, qd, qdd]
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * (1.0 + b.abs())
}

/// Every path against the reference on `len` states, with the kernels in full precision.
fn check(model: &RbfModel, len: usize) {
    let model = &model.clone().with_accuracy(Accuracy::Full);
    let n = model.dof();
    let p = model.params();
    let [q, qd, qdd] = states(n, len, len as u64);
    let mut tau = vec![f64::NAN; n * len];
    let mut scratch = Vec::new();
    model.inverse_dynamics_batch(
        StateBatch::new(n, len, &q, &qd, &qdd),
        &mut tau,
        &mut scratch,
    );
    let mut portable = vec![f64::NAN; n * len];
    let batch = StateBatch::new(n, len, &q, &qd, &qdd);
    model.predict(&batch, &mut portable, &mut scratch, Kernels::Portable);
    let (mut a, mut b, mut c, mut one) = (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    for s in 0..len {
        for i in 0..n {
            a[i] = q[i * len + s];
            b[i] = qd[i * len + s];
            c[i] = qdd[i * len + s];
        }
        let want = reference::torque(p, &a, &b, &c);
        model.inverse_dynamics(&a, &b, &c, &mut one);
        for i in 0..n {
            let (got, port) = (tau[i * len + s], portable[i * len + s]);
            assert!(
                close(got, want[i]) && close(one[i], want[i]) && close(port, want[i]),
                "len {len}, state {s}, joint {i}: batch {got}, single {}, portable {port}, \
                 reference {}",
                one[i],
                want[i]
            );
        }
        if s % 16 == 0 {
            let (m, want) = (model.mass_matrix(&a), reference::mass_matrix(p, &a));
            for (x, y) in m.iter().zip(&want) {
                assert!(close(*x, *y), "M^: {x} vs reference {y}");
            }
        }
    }
}

/// A batch of 7 rows of `group` states whose rows 2 to 4 repeat row 0's positions and
/// accelerations with other velocities (some zero): evaluated with those [`VelocityRows`], it
/// gives the plain batch's torques to the bit, in the model's own accuracy and in both
/// precisions.
fn velocity_rows_agree(model: &RbfModel, group: usize) {
    let n = model.dof();
    let (rows, len) = (
        VelocityRows {
            group,
            start: 2,
            end: 5,
        },
        7 * group,
    );
    let [mut q, mut qd, mut qdd] = states(n, len, 40 + group as u64);
    for i in 0..n {
        for r in rows.start..rows.end {
            for m in 0..group {
                let (to, from) = (i * len + r * group + m, i * len + m);
                q[to] = q[from];
                qdd[to] = qdd[from];
                if (r + m) % 5 == 0 {
                    qd[to] = 0.0;
                }
            }
        }
    }
    let batch = StateBatch::new(n, len, &q, &qd, &qdd);
    for model in [
        model.clone(),
        model.clone().with_accuracy(Accuracy::Full),
        model.clone().with_accuracy(Accuracy::Single),
    ] {
        let (mut plain, mut shared) = (vec![f64::NAN; n * len], vec![f64::NAN; n * len]);
        let mut scratch = Vec::new();
        model.inverse_dynamics_batch(batch, &mut plain, &mut scratch);
        model.inverse_dynamics_batch_velocity_rows(batch, rows, &mut shared, &mut scratch);
        for (k, (a, b)) in shared.iter().zip(&plain).enumerate() {
            assert_eq!(
                a.to_bits(),
                b.to_bits(),
                "group {group}, entry {k}: {a} vs {b}"
            );
        }
    }
}

#[test]
fn velocity_rows_that_do_not_fit_are_a_plain_batch() {
    let m = fixture();
    let n = m.dof();
    let [q, qd, qdd] = states(n, 10, 5);
    let batch = StateBatch::new(n, 10, &q, &qd, &qdd);
    let (mut plain, mut shared) = (vec![0.0; n * 10], vec![0.0; n * 10]);
    let mut scratch = Vec::new();
    m.inverse_dynamics_batch(batch, &mut plain, &mut scratch);
    for rows in [
        VelocityRows {
            group: 0,
            start: 1,
            end: 2,
        },
        VelocityRows {
            group: 5,
            start: 0,
            end: 1,
        },
        VelocityRows {
            group: 5,
            start: 1,
            end: 1,
        },
        VelocityRows {
            group: 4,
            start: 1,
            end: 3,
        },
    ] {
        assert!(!rows.fits(10), "{rows:?}");
        m.inverse_dynamics_batch_velocity_rows(batch, rows, &mut shared, &mut scratch);
        assert_eq!(shared, plain, "{rows:?}");
    }
    assert!(
        VelocityRows {
            group: 5,
            start: 1,
            end: 2
        }
        .fits(10)
    );
}

/// Rows that do not repeat row 0's positions are a caller's bug, caught in debug builds.
#[cfg(debug_assertions)]
#[test]
#[should_panic(expected = "does not repeat")]
fn velocity_rows_that_move_a_position_are_caught() {
    let m = fixture();
    let n = m.dof();
    let [q, qd, qdd] = states(n, 10, 6);
    let batch = StateBatch::new(n, 10, &q, &qd, &qdd);
    let mut tau = vec![0.0; n * 10];
    let rows = VelocityRows {
        group: 5,
        start: 1,
        end: 2,
    };
    m.inverse_dynamics_batch_velocity_rows(batch, rows, &mut tau, &mut Vec::new());
}

fn lengths() -> [usize; 4] {
    [1, 9, CHUNK, CHUNK + 5]
}

/// The fixture with `G^` in the given form (random weights of the right shape for the
/// other form).
fn with_gravity(gravity: Gravity) -> RbfParams {
    let mut p: RbfParams = fixture().into();
    if p.gravity != gravity {
        let (n, ng) = (p.dof, p.g_layer.neurons());
        let len = match gravity {
            Gravity::Network => (ng + 1) * n,
            Gravity::Potential => n + ng,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        p.g_weights = (0..len).map(|_| rng.random_range(-5.0..5.0)).collect();
        p.gravity = gravity;
    }
    p
}

/// Gives every neuron of `h` its own input weights (some exactly zero, as the chain
/// structure's are).
fn per_neuron(h: &mut HiddenLayer, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    h.input_weights = (0..h.neurons() * h.dim)
        .map(|k| {
            if k % 5 == 0 {
                0.0
            } else {
                rng.random_range(0.05..1.5)
            }
        })
        .collect();
}

/// The M-weights zero in blocks (entry `p` from neuron `start(p)` on; neuron 3 serves
/// nothing; entries 18.. only the bias), as the chain form's are.
fn sparse_m(p: &mut RbfParams) {
    let (nm, t) = (p.m_layer.neurons(), tri_len(p.dof));
    for j in 1..=nm {
        for e in 0..t {
            let start = [1, 1, 9, 9, 9, 30, 30, 50][e.min(7)];
            if j < start || j == 3 || e >= 18 {
                p.m_weights[j * t + e] = 0.0;
            }
        }
    }
}

/// Input weights: none, one vector per layer, or one per neuron.
#[derive(Debug, Clone, Copy)]
enum Weights {
    None,
    Layer,
    PerNeuron,
}

/// One agreement test across the forms: both `C^` forms, both `G^` forms, dense and sparse
/// (chain-like) M-weights, every kind of input weights, with and without friction.
#[test]
fn every_path_agrees_with_the_reference_in_every_form() {
    let mut forms = 0;
    for coriolis in [Coriolis::Christoffel, Coriolis::Network] {
        for gravity in [Gravity::Network, Gravity::Potential] {
            for sparse in [false, true] {
                for weights in [Weights::None, Weights::Layer, Weights::PerNeuron] {
                    let mut p = with_gravity(gravity);
                    p.coriolis = coriolis;
                    if sparse {
                        sparse_m(&mut p);
                    } else {
                        // The shipped model's chain zeros filled in.
                        let mut rng = ChaCha8Rng::seed_from_u64(8);
                        for w in p.m_weights.iter_mut().filter(|w| **w == 0.0) {
                            *w = rng.random_range(-0.5..0.5);
                        }
                    }
                    let layer: Vec<f64> = vec![0.0, 1.0, 0.7, 0.5, 0.5, 0.2];
                    for (k, h) in [&mut p.m_layer, &mut p.g_layer].into_iter().enumerate() {
                        match weights {
                            Weights::None => h.input_weights.clear(),
                            Weights::Layer => h.input_weights = layer.clone(),
                            Weights::PerNeuron => per_neuron(h, 3 + k as u64),
                        }
                    }
                    if let Weights::PerNeuron = weights {
                        per_neuron(&mut p.c_layer, 6);
                    }
                    if forms % 2 == 1 {
                        p.friction.clear();
                    }
                    let m = RbfModel::try_from(p).expect("valid model");
                    assert_eq!(m.prep.m_sparse.is_some(), sparse, "the sparse blocks pay");
                    let lens = lengths();
                    for len in if forms == 0 { &lens[..] } else { &lens[..2] } {
                        check(&m, *len);
                    }
                    velocity_rows_agree(&m, 9);
                    forms += 1;
                }
            }
        }
    }
    assert_eq!(forms, 24);
}

/// The shipped model, as shipped, on batches that straddle blocks.
#[test]
fn the_shipped_model_agrees_with_the_reference() {
    let m = fixture();
    assert_eq!(m.params().coriolis, Coriolis::Christoffel);
    for len in [5, 36, 3 * CHUNK + 17] {
        check(&m, len);
    }
    for group in [1, 12, CHUNK + 3] {
        velocity_rows_agree(&m, group);
    }
}

/// The shipped model's torques on 64 seeded states as the project's previous build computed
/// them (`jouleplan predict` before the evaluation became one; file made as
/// `fixtures/README.md` says): unchanged to round-off, on every path.
#[test]
fn the_shipped_model_predicts_what_it_predicted_before() {
    #[derive(serde::Deserialize)]
    struct Line {
        q: Vec<f64>,
        qd: Vec<f64>,
        qdd: Vec<f64>,
        tau: Vec<f64>,
    }
    let full = fixture();
    assert_eq!(full.accuracy(), Accuracy::Full, "the default");
    let single = fixture().with_accuracy(Accuracy::Single);
    let n = full.dof();
    let text = include_str!("../../../../fixtures/reference/rbf-model-predictions.jsonl");
    let lines: Vec<Line> = text
        .lines()
        .map(|l| serde_json::from_str(l).expect("a line of the fixture"))
        .collect();
    assert_eq!(lines.len(), 64);
    let len = lines.len();
    let joint_major = |f: &dyn Fn(&Line) -> &Vec<f64>| -> Vec<f64> {
        (0..n)
            .flat_map(|i| lines.iter().map(move |l| f(l)[i]))
            .collect()
    };
    let (q, qd, qdd) = (
        joint_major(&|l| &l.q),
        joint_major(&|l| &l.qd),
        joint_major(&|l| &l.qdd),
    );
    // The largest change relative to `1 + |tau|` over the batch and the single-state path.
    let worst = |m: &RbfModel| {
        let mut tau = vec![0.0; n * len];
        m.inverse_dynamics_batch(
            StateBatch::new(n, len, &q, &qd, &qdd),
            &mut tau,
            &mut Vec::new(),
        );
        let mut one = vec![0.0; n];
        let mut worst: f64 = 0.0;
        for (s, l) in lines.iter().enumerate() {
            m.inverse_dynamics(&l.q, &l.qd, &l.qdd, &mut one);
            for i in 0..n {
                for got in [tau[i * len + s], one[i]] {
                    worst = worst.max((got - l.tau[i]).abs() / (1.0 + l.tau[i].abs()));
                }
            }
        }
        worst
    };
    let (full, single) = (worst(&full), worst(&single));
    assert!(
        full <= 1e-12,
        "full precision: largest relative change {full:e}"
    );
    // Single precision (every step in f32): 1.0e-4 of `1 + |tau|` here, about 1e-2 N*m, an
    // eighth of the model's own test RMSE (0.08 N*m, 0.8 % of the torque's spread).
    assert!(
        single <= 2e-4,
        "single precision: largest relative change {single:e}"
    );
    assert!(single > 1e-12, "the single-precision path was taken");
}

#[test]
fn a_state_does_not_depend_on_its_neighbours_in_the_batch() {
    let m = fixture();
    let n = m.dof();
    let len = 200;
    let [q, qd, qdd] = states(n, len, 3);
    let mut all = vec![0.0; n * len];
    let mut scratch = Vec::new();
    m.inverse_dynamics_batch(
        StateBatch::new(n, len, &q, &qd, &qdd),
        &mut all,
        &mut scratch,
    );
    // The last 50 states on their own.
    let tail = |v: &[f64]| -> Vec<f64> {
        (0..n)
            .flat_map(|i| v[i * len + 150..(i + 1) * len].to_vec())
            .collect()
    };
    let mut part = vec![0.0; n * 50];
    let (tq, tqd, tqdd) = (tail(&q), tail(&qd), tail(&qdd));
    let states = StateBatch::new(n, 50, &tq, &tqd, &tqdd);
    m.inverse_dynamics_batch(states, &mut part, &mut scratch);
    assert_eq!(part, tail(&all));
}

/// A batch of one block is split between two threads (a line search's single candidate): each
/// part's torques are the states' own, to the bit, in both precisions.
#[test]
fn a_batch_split_between_threads_is_its_states_one_by_one() {
    use crate::identify::rbf::eval::split_point;
    let m = fixture();
    let n = m.dof();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    pool.install(|| {
        assert_eq!(split_point(36), Some(16));
        assert_eq!(split_point(CHUNK + 1), None);
        assert_eq!(split_point(31), None);
        for len in [32, 36, 77, CHUNK] {
            let [q, qd, qdd] = states(n, len, 11 + len as u64);
            let batch = StateBatch::new(n, len, &q, &qd, &qdd);
            let (mut full, mut ranking) = (vec![f64::NAN; n * len], vec![f64::NAN; n * len]);
            let mut scratch = Vec::new();
            m.inverse_dynamics_batch(batch, &mut full, &mut scratch);
            m.inverse_dynamics_batch_ranking(batch, &mut ranking, &mut scratch);
            let (mut a, mut b, mut c) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
            let (mut one, mut one_ranking) = (vec![0.0; n], vec![0.0; n]);
            for s in 0..len {
                for i in 0..n {
                    (a[i], b[i], c[i]) = (q[i * len + s], qd[i * len + s], qdd[i * len + s]);
                }
                let single = StateBatch::one(&a, &b, &c);
                m.inverse_dynamics_batch(single, &mut one, &mut scratch);
                m.inverse_dynamics_batch_ranking(single, &mut one_ranking, &mut scratch);
                for i in 0..n {
                    let at = i * len + s;
                    assert_eq!(full[at].to_bits(), one[i].to_bits(), "len {len}, state {s}");
                    assert_eq!(ranking[at].to_bits(), one_ranking[i].to_bits());
                }
            }
        }
    });
}

/// The single-state path reuses its thread's scratch: it gives the same bits every time, also
/// after a larger model used the buffer.
#[test]
fn single_states_are_repeatable_on_a_shared_scratch() {
    let m = fixture();
    let n = m.dof();
    let [q, qd, qdd] = states(n, 1, 5);
    let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
    m.inverse_dynamics(&q, &qd, &qdd, &mut a);
    let mut bigger: RbfParams = m.clone().into();
    per_neuron(&mut bigger.m_layer, 9);
    let bigger = RbfModel::try_from(bigger).expect("valid model");
    bigger.inverse_dynamics(&q, &qd, &qdd, &mut b);
    m.inverse_dynamics(&q, &qd, &qdd, &mut b);
    assert_eq!(a, b);
}

/// Single precision: the vector lanes (AVX-512 or AVX2) and the portable code against each other
/// and against full precision, on the shipped model and the forms' variants.
#[test]
fn single_precision_kernels_stay_within_their_bound() {
    for coriolis in [Coriolis::Christoffel, Coriolis::Network] {
        let mut p: RbfParams = fixture().into();
        p.coriolis = coriolis;
        let single = RbfModel::try_from(p)
            .expect("valid model")
            .with_accuracy(Accuracy::Single);
        let full = single.clone().with_accuracy(Accuracy::Full);
        let n = single.dof();
        let len = CHUNK + 13;
        let [q, qd, qdd] = states(n, len, 29);
        let batch = StateBatch::new(n, len, &q, &qd, &qdd);
        let mut scratch = Vec::new();
        let mut run = |m: &RbfModel, kernels| {
            let mut tau = vec![f64::NAN; n * len];
            m.predict(&batch, &mut tau, &mut scratch, kernels);
            tau
        };
        let (best, portable) = (run(&single, Kernels::Best), run(&single, Kernels::Portable));
        let exact = run(&full, Kernels::Best);
        let rel = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(a, b)| (a - b).abs() / (1.0 + b.abs()))
                .fold(0.0f64, f64::max)
        };
        // Measured: at most 5.9e-5 (vector lanes against full precision).
        assert!(rel(&best, &exact) <= 1e-4, "{:e}", rel(&best, &exact));
        assert!(
            rel(&portable, &exact) <= 1e-4,
            "{:e}",
            rel(&portable, &exact)
        );
        assert!(rel(&best, &portable) <= 1e-4, "{:e}", rel(&best, &portable));
    }
}

/// The ranking evaluation is the single-precision one whatever the model's accuracy, through
/// every wrapper that forwards it (document, payload), and the full evaluation stays full.
#[test]
fn the_ranking_evaluation_is_single_precision() {
    use crate::dynamics::{Payload, Ranking, WithPayload};
    let full = fixture();
    assert_eq!(full.accuracy(), Accuracy::Full);
    let single = fixture().with_accuracy(Accuracy::Single);
    let n = full.dof();
    let len = CHUNK + 5;
    let [q, qd, qdd] = states(n, len, 31);
    let batch = |m: &dyn InverseDynamics| {
        let mut tau = vec![f64::NAN; n * len];
        m.inverse_dynamics_batch(
            StateBatch::new(n, len, &q, &qd, &qdd),
            &mut tau,
            &mut Vec::new(),
        );
        tau
    };
    let exact = batch(&full);
    let ranked = batch(&Ranking(&full));
    assert_eq!(
        ranked,
        batch(&single),
        "the ranking batch is the single-precision batch"
    );
    assert_ne!(ranked, exact, "single precision differs somewhere");
    // A payload adds the same rigid-body torque to either evaluation.
    let robot = crate::robot::Robot::from_json(crate::identify::tests::FIXTURE).unwrap();
    let payload = Payload {
        mass_kg: 2.0,
        com_m: [0.03, -0.02, 0.12],
        inertia_kg_m2: [0.012, 0.010, 0.006, 0.001, -0.0005, 0.0008],
    };
    let carried = WithPayload::new(&full, &robot, &payload);
    let carried_single = WithPayload::new(&single, &robot, &payload);
    assert_eq!(batch(&Ranking(&carried)), batch(&carried_single));
    assert_ne!(batch(&Ranking(&carried)), batch(&carried));
}
