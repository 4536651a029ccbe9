//! The hidden layers a whale encodes: farthest-point centres, spreads from the nearest fellow
//! centre, kernel mixes, the chain form's groups, and the input relevance the input weights
//! derive from.

use super::super::fit::fit_output_weights;
use super::super::model::{
    Coriolis, Gravity, HiddenLayer, Kernel, Normalisation, RbfModel, Structure,
};
use crate::identify::Samples;

/// Training inputs shared by all whales.
pub(super) struct Prepared<'a> {
    pub dof: usize,
    pub norm: Normalisation,
    pub train: Samples<'a>,
    pub validation: Samples<'a>,
    /// Normalised training inputs: `x_q` rows and `[x_q, x_v]` rows.
    pub xq: Vec<f64>,
    pub xc: Vec<f64>,
    order_c: Vec<usize>,
    pub friction: bool,
}

impl<'a> Prepared<'a> {
    pub fn new(
        norm: Normalisation,
        train: Samples<'a>,
        validation: Samples<'a>,
        max_c: usize,
        friction: bool,
    ) -> Self {
        let n = train.dof();
        let s = train.len();
        let mut xq = vec![0.0; s * n];
        let mut xc = vec![0.0; s * 2 * n];
        for i in 0..s {
            let (q, qd, _, _) = train.row(i);
            norm.apply(
                q,
                qd,
                &mut xq[i * n..(i + 1) * n],
                &mut xc[i * 2 * n..(i + 1) * 2 * n],
            );
        }
        let (order_c, _) = farthest_point_order(&xc, 2 * n, max_c);
        Self {
            dof: n,
            norm,
            train,
            validation,
            xq,
            xc,
            order_c,
            friction,
        }
    }

    /// The C layer: the first `count` points of the farthest-point ordering of `[x_q, x_v]`.
    pub fn c_layer(&self, count: usize, log_scale: f64, mix: f64) -> HiddenLayer {
        let dim = 2 * self.dof;
        let count = count.min(self.order_c.len());
        layer_from_order(
            &self.xc,
            dim,
            &self.order_c[..count],
            log_scale,
            mix,
            Vec::new(),
        )
    }

    /// The farthest-point ordering of the training positions under the input weights `w`.
    pub fn q_order(&self, w: &[f64], count: usize) -> Vec<usize> {
        let n = self.dof;
        let weighted: Vec<f64> = self
            .xq
            .chunks_exact(n)
            .flat_map(|x| x.iter().zip(w).map(|(a, b)| a * b))
            .collect();
        farthest_point_order(&weighted, n, count).0
    }
}

/// A layer with centres `points[order]`; neuron j's spread is `exp(log_scale)` times the
/// (weighted) distance to its nearest fellow centre; a fraction `mix` of the neurons is
/// Gaussian, the rest inverse multiquadric.
pub(super) fn layer_from_order(
    points: &[f64],
    dim: usize,
    order: &[usize],
    log_scale: f64,
    mix: f64,
    input_weights: Vec<f64>,
) -> HiddenLayer {
    let count = order.len();
    let centres: Vec<f64> = order
        .iter()
        .flat_map(|&i| points[i * dim..(i + 1) * dim].iter().copied())
        .collect();
    let w = |d: usize| input_weights.get(d).copied().unwrap_or(1.0);
    let scale = log_scale.exp();
    let spreads = (0..count)
        .map(|j| {
            let cj = &centres[j * dim..(j + 1) * dim];
            let nearest = (0..count)
                .filter(|&k| k != j)
                .map(|k| {
                    let ck = &centres[k * dim..(k + 1) * dim];
                    (0..dim)
                        .map(|d| (w(d) * (cj[d] - ck[d])).powi(2))
                        .sum::<f64>()
                })
                .fold(f64::INFINITY, f64::min)
                .sqrt();
            // A lone centre spans the unit box.
            let d = if nearest.is_finite() {
                nearest
            } else {
                (0..dim).map(|d| w(d) * w(d)).sum::<f64>().sqrt()
            };
            scale * d.max(1e-3)
        })
        .collect();
    // Golden-ratio sequence: the kernel types are spread evenly over the ordering.
    let kernels = (0..count)
        .map(|j| {
            let h = ((j + 1) as f64 * 0.618_033_988_749_895).fract();
            if h < mix {
                Kernel::Gaussian
            } else {
                Kernel::InverseMultiquadric
            }
        })
        .collect();
    HiddenLayer {
        dim,
        centres,
        spreads,
        kernels,
        input_weights,
    }
}

/// Neurons of chain group `a` ([`Mass::Chain`](crate::identify::rbf::Mass::Chain)) for `count` neurons in group 0: halved from
/// group to group (entries further down the chain depend on fewer joints), at least one.
pub fn chain_group_size(count: usize, a: usize) -> usize {
    (count >> a.min(usize::BITS as usize - 1)).max(1)
}

/// The M layer of [`Mass::Chain`]: for each triangle row `a < n - 1` a group of
/// [`chain_group_size`] neurons whose input weights are `weights` with `q_0 ..= q_a` zeroed,
/// centres a farthest-point ordering of the training inputs in that metric and spreads `exp
/// (log_scale)` times the group's nearest-centre distance (the last row, `M_(n-1)(n-1)`, is
/// constant and served by the bias alone). Each neuron carries its group's weights.
pub(super) fn chain_layer(
    prep: &Prepared<'_>,
    count: usize,
    log_scale: f64,
    mix: f64,
    weights: &[f64],
) -> HiddenLayer {
    let n = prep.dof;
    let mut layer = HiddenLayer {
        dim: n,
        centres: Vec::new(),
        spreads: Vec::new(),
        kernels: Vec::new(),
        input_weights: Vec::new(),
    };
    for a in 0..n.saturating_sub(1) {
        let w: Vec<f64> = (0..n)
            .map(|d| if d <= a { 0.0 } else { weights[d] })
            .collect();
        let order = prep.q_order(&w, chain_group_size(count, a));
        let group = layer_from_order(&prep.xq, n, &order, log_scale, mix, w.clone());
        for _ in 0..group.neurons() {
            layer.input_weights.extend(&w);
        }
        layer.centres.extend(group.centres);
        layer.spreads.extend(group.spreads);
        layer.kernels.extend(group.kernels);
    }
    layer
}

/// How much each joint position matters to `M^(q)` and to `G^(q)`, in `[0, 1]` (the largest
/// is 1), estimated from the training data alone by a pilot least-squares fit.
#[derive(Debug, Clone, PartialEq)]
pub struct Relevance {
    pub m: Vec<f64>,
    pub g: Vec<f64>,
}

impl Relevance {
    /// Input weights `r_d^gamma`: `gamma = 0` treats every input alike, larger values trust the
    /// estimate more (an input of relevance 0 is ignored for any `gamma > 0`).
    pub fn weights(&self, r: &[f64], gamma: f64) -> Vec<f64> {
        r.iter()
            .map(|&v| if gamma <= 0.0 { 1.0 } else { v.powf(gamma) })
            .collect()
    }
}

/// Rounds of [`input_relevance`]: a pilot fit with equal input weights, then refits with the
/// latest estimate as weights (each sharpens it: an irrelevant input no longer aliases).
const RELEVANCE_ROUNDS: usize = 4;
/// Samples the sensitivities of [`input_relevance`] are averaged over (at most).
const RELEVANCE_SAMPLES: usize = 400;

/// Estimates how much each joint position matters to `M^` and `G^` before the search.
///
/// A pilot model (the search's largest M and half its largest G network, C reduced to its bias,
/// fixed mid-range spreads and a light ridge) is fitted to the training set, and the relevance
/// of input `d` is the RMS over training states of its sensitivities,
/// `||(dM^/dx_d) qdd||` for M and `||dG^/dx_d||` for G (central differences in the normalised
/// input `x_d`), each scaled so that the largest is 1. Further rounds refit with the estimate
/// as input weights and measure again. For a serial arm this finds, from data alone, that the
/// first joint does not enter `M` (nor `G` when its axis is vertical) and how little the wrist
/// does. Only the training set is used; if a fit fails, the estimate so far (at first, equal
/// relevance) is kept.
pub(super) fn input_relevance(
    prep: &Prepared<'_>,
    max: [usize; 3],
    coriolis: Coriolis,
    gravity: Gravity,
) -> Relevance {
    let n = prep.dof;
    let mut relevance = Relevance {
        m: vec![1.0; n],
        g: vec![1.0; n],
    };
    let (nm, ng) = (max[0].max(1), (max[2] / 2).max(1));
    let log_scale = 2f64.ln();
    for _ in 0..RELEVANCE_ROUNDS {
        let (wm, wg) = (relevance.m.clone(), relevance.g.clone());
        let order_m = prep.q_order(&wm, nm);
        let order_g = prep.q_order(&wg, ng);
        let structure = Structure {
            m: layer_from_order(&prep.xq, n, &order_m, log_scale, 0.5, wm),
            c: prep.c_layer(0, 0.0, 0.5),
            g: layer_from_order(&prep.xq, n, &order_g, log_scale, 0.5, wg),
            friction: prep.friction,
            coriolis,
            gravity,
            m_chain: false,
        };
        let Ok(model) = fit_output_weights(&structure, &prep.norm, &prep.train, 1e-6) else {
            break;
        };
        match sensitivities(&model, &prep.norm, &prep.train) {
            Some(r) => relevance = r,
            None => break,
        }
    }
    relevance
}

/// The pilot least-squares estimate of [`Relevance`] on `train` for networks of at most `max` neurons `[M, C, G]`.
pub fn estimate_relevance(
    norm: Normalisation,
    train: Samples<'_>,
    max: [usize; 3],
    friction: bool,
    coriolis: Coriolis,
    gravity: Gravity,
) -> Relevance {
    let prep = Prepared::new(norm, train, train, max[1], friction);
    input_relevance(&prep, max, coriolis, gravity)
}

/// The sensitivities of a fitted model's `M^` and `G^` to each normalised position input (see
/// [`input_relevance`]), scaled to a largest value of 1; `None` if either vanishes.
fn sensitivities(
    model: &RbfModel,
    norm: &Normalisation,
    samples: &Samples<'_>,
) -> Option<Relevance> {
    const H: f64 = 1e-4;
    let n = samples.dof();
    let count = samples.len().min(RELEVANCE_SAMPLES);
    let (mut sm, mut sg) = (vec![0.0; n], vec![0.0; n]);
    let mut q_shift = vec![0.0; n];
    for k in 0..count {
        let (q, _, qdd, _) = samples.row(k * samples.len() / count);
        for d in 0..n {
            let step = H * norm.q_half_range[d];
            q_shift.copy_from_slice(q);
            q_shift[d] = q[d] + step;
            let (mp, gp) = (model.mass_matrix(&q_shift), model.gravity(&q_shift));
            q_shift[d] = q[d] - step;
            let (mm, gm) = (model.mass_matrix(&q_shift), model.gravity(&q_shift));
            for i in 0..n {
                let dm: f64 = (0..n)
                    .map(|j| (mp[i * n + j] - mm[i * n + j]) * qdd[j])
                    .sum::<f64>()
                    / (2.0 * H);
                let dg = (gp[i] - gm[i]) / (2.0 * H);
                sm[d] += dm * dm;
                sg[d] += dg * dg;
            }
        }
    }
    let scaled = |s: Vec<f64>| {
        let r: Vec<f64> = s.iter().map(|v| v.sqrt()).collect();
        let top = r.iter().fold(0.0f64, |a, &b| a.max(b));
        (top > 0.0 && top.is_finite()).then(|| r.iter().map(|v| v / top).collect::<Vec<f64>>())
    };
    Some(Relevance {
        m: scaled(sm)?,
        g: scaled(sg)?,
    })
}

/// Orders points so that every prefix is spread over the data (farthest-point sampling).
///
/// Starts from the point nearest the centroid; each next point is the one farthest from those
/// already chosen. Returns the indices and, for each prefix length `k`, the covering radius
/// (the largest distance from any point to its nearest chosen one) after `k` points.
pub fn farthest_point_order(points: &[f64], dim: usize, count: usize) -> (Vec<usize>, Vec<f64>) {
    let total = points.len() / dim;
    let count = count.min(total);
    if count == 0 {
        return (Vec::new(), Vec::new());
    }
    let mut centroid = vec![0.0; dim];
    for p in points.chunks_exact(dim) {
        for (c, x) in centroid.iter_mut().zip(p) {
            *c += x / total as f64;
        }
    }
    let dist2 = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>();
    let first = (0..total)
        .min_by(|&a, &b| {
            dist2(&points[a * dim..(a + 1) * dim], &centroid)
                .total_cmp(&dist2(&points[b * dim..(b + 1) * dim], &centroid))
        })
        .unwrap_or(0);
    let mut order = vec![first];
    let mut nearest: Vec<f64> = (0..total)
        .map(|i| {
            dist2(
                &points[i * dim..(i + 1) * dim],
                &points[first * dim..(first + 1) * dim],
            )
        })
        .collect();
    let mut radius = Vec::with_capacity(count);
    loop {
        let (far, r2) =
            nearest.iter().enumerate().fold(
                (0, -1.0),
                |best, (i, &d)| if d > best.1 { (i, d) } else { best },
            );
        radius.push(r2.max(0.0).sqrt());
        if order.len() == count {
            break;
        }
        order.push(far);
        let fp = &points[far * dim..(far + 1) * dim];
        for (i, d) in nearest.iter_mut().enumerate() {
            let nd = dist2(&points[i * dim..(i + 1) * dim], fp);
            if nd < *d {
                *d = nd;
            }
        }
    }
    (order, radius)
}
