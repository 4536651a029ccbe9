//! Batched prediction: many states through the three networks as dense products.
//!
//! The planner evaluates whole populations (every whale at every quadrature node), so the RBF
//! model is evaluated on blocks of up to [`CHUNK`] states at once. Per block, with `S` states
//! stored column by column (state index fastest, `S` padded to a multiple of 8 rows):
//!
//! 1. inputs are normalised into `S x n` (`x_q`) and `S x 2n` (`[x_q, x_v]`) blocks;
//! 2. each hidden layer fills an `S x (N + 1)` activation block, neuron by neuron over all
//!    states (the loops vectorise: the kernel is fixed per neuron and [`fastmath::exp`] is
//!    branch-free), with `2 psi'(r) / sigma^2` beside it where input gradients are needed;
//! 3. the output weights are applied as matrix products ([`super::gemm`]: register tiles
//!    over weights transposed once when the model is built, AVX-512 or AVX2 when present):
//!    `G = A_G W_G`, `M^ = A_M W_M`, `C^ = A_C W_C` and, for the Christoffel form,
//!    `dM^/dt = Adot_M W_M` and `kappa = rho W_M^T` (`rho_p = qd_a qd_b` over the triangle),
//!    whose contraction with the activation gradients gives `-1/2 d(qd^T M^ qd)/dq`;
//! 4. the small per-state contractions with `qdd` and `qd` finish the torque.
//!
//! Squared distances and the activation gradients' contractions are matrix products too
//! (`|x - c|^2 = |x|^2 + |c|^2 - 2 x.c`), so results differ from the scalar path
//! ([`RbfModel`]'s `inverse_dynamics`) by round-off only (tested at 1e-12 relative). A state's
//! torque depends on that state alone, not on its block. No allocation once `scratch` has
//! grown to one block's size.

use super::gemm::{Isa, PAD, gemm};
use super::{Coriolis, Gravity, HiddenLayer, Kernel, RbfModel, fastmath, tri_len};
use crate::dynamics::sign;

/// States per block: large enough for efficient products, small enough that a block's
/// working set (about 4 KiB per state for the reference model) stays in the L2 cache.
pub const CHUNK: usize = 128;

/// Constants of one layer for the batched distances `|x' - c'|^2 = |x'|^2 + |c'|^2 - 2 x'.c'`
/// (primes: scaled by the input weights).
///
/// With weights per neuron ([`HiddenLayer::per_neuron_weights`]) the layer is evaluated in
/// [`Run`]s of consecutive neurons sharing one weight vector (the chain form's groups), each
/// over the inputs of nonzero weight only.
#[derive(Debug, Clone, PartialEq)]
struct LayerPrep {
    /// `-2 w_d c_jd` (weighted centres), `dim x neurons` row-major: the right factor of the
    /// distance product.
    cw_t: Vec<f64>,
    /// `|c'_j|^2`.
    cn: Vec<f64>,
    /// Per neuron: the runs (empty otherwise).
    runs: Vec<Run>,
}

/// Neurons `j0..j1` of a layer with weights per neuron that share one weight vector.
#[derive(Debug, Clone, PartialEq)]
struct Run {
    j0: usize,
    j1: usize,
    /// The inputs of nonzero weight, and their weights.
    dims: Vec<usize>,
    w: Vec<f64>,
    /// `-2 w_d c_jd` over `dims`, `k x len` row-major, and `|c'_j|^2`.
    cw_t: Vec<f64>,
    cn: Vec<f64>,
    /// The centres over `dims`, `len x k` and `k x len` row-major.
    c: Vec<f64>,
    c_t: Vec<f64>,
}

impl Run {
    fn new(h: &HiddenLayer, j0: usize, j1: usize) -> Self {
        let dim = h.dim;
        let weights = &h.input_weights[j0 * dim..(j0 + 1) * dim];
        let dims: Vec<usize> = (0..dim).filter(|&d| weights[d] != 0.0).collect();
        let w: Vec<f64> = dims.iter().map(|&d| weights[d]).collect();
        let (len, k) = (j1 - j0, dims.len());
        let c: Vec<f64> = (j0..j1)
            .flat_map(|j| dims.iter().map(move |&d| h.centres[j * dim + d]))
            .collect();
        let cw: Vec<f64> = c
            .iter()
            .enumerate()
            .map(|(i, c)| w[i % k.max(1)] * c)
            .collect();
        let cn = (0..len)
            .map(|j| cw[j * k..(j + 1) * k].iter().map(|v| v * v).sum())
            .collect();
        Self {
            j0,
            j1,
            cw_t: transpose(&cw, len, k, -2.0),
            cn,
            c_t: transpose(&c, len, k, 1.0),
            c,
            dims,
            w,
        }
    }
}

impl LayerPrep {
    fn new(h: &HiddenLayer) -> Self {
        let (dim, nn) = (h.dim, h.neurons());
        if h.per_neuron_weights() {
            let same = |a: usize, b: usize| {
                h.input_weights[a * dim..(a + 1) * dim] == h.input_weights[b * dim..(b + 1) * dim]
            };
            let mut runs = Vec::new();
            let mut j0 = 0;
            for j in 1..=nn {
                if j == nn || !same(j0, j) {
                    runs.push(Run::new(h, j0, j));
                    j0 = j;
                }
            }
            return Self {
                cw_t: Vec::new(),
                cn: Vec::new(),
                runs,
            };
        }
        let w = |d: usize| h.input_weights.get(d).copied().unwrap_or(1.0);
        let cw: Vec<f64> = h
            .centres
            .iter()
            .enumerate()
            .map(|(k, c)| w(k % dim) * c)
            .collect();
        let cn = cw
            .chunks_exact(dim)
            .map(|c| c.iter().map(|v| v * v).sum())
            .collect();
        Self {
            cw_t: transpose(&cw, nn, dim, -2.0),
            cn,
            runs: Vec::new(),
        }
    }

    fn per_neuron(&self) -> bool {
        !self.runs.is_empty()
    }
}

/// `f a^T` of a row-major `rows x cols` matrix, row-major `cols x rows`.
fn transpose(a: &[f64], rows: usize, cols: usize, f: f64) -> Vec<f64> {
    (0..cols)
        .flat_map(|c| (0..rows).map(move |r| f * a[r * cols + c]))
        .collect()
}

/// The block structure of sparse M-weights (such as [`super::Mass::Chain`]'s): entries whose
/// weights are nonzero only from some neuron on, and neurons that serve only a prefix of the
/// entries, so that `M^ = A W` and `kappa = rho W^T` skip the exact zeros (the products are
/// the same, as a skipped term is `0 * a` of a finite activation).
#[derive(Debug, Clone, PartialEq)]
struct SparseM {
    /// `(e0, e1, s, W[s.., e0..e1] row-major)`: entries `e0..e1` use activation columns
    /// `s ..` (`s >= 1`) besides the bias.
    up: Vec<(usize, usize, usize, Vec<f64>)>,
    /// `W[0, ..]`, the bias row.
    bias: Vec<f64>,
    /// `(j0, j1, end, W[j0..j1, ..end]^T row-major)`: neurons `j0..j1` (activation columns,
    /// `>= 1`) serve entries `..end` only.
    kappa: Vec<(usize, usize, usize, Vec<f64>)>,
}

impl SparseM {
    /// The blocks of `w` (`(nm + 1) x t` row-major), or `None` if skipping would save little
    /// (under a fifth of the products).
    fn new(w: &[f64], nm: usize, t: usize) -> Option<Self> {
        let at = |j: usize, p: usize| w[j * t + p];
        let start: Vec<usize> = (0..t)
            .map(|p| (1..=nm).find(|&j| at(j, p) != 0.0).unwrap_or(nm + 1))
            .collect();
        let end: Vec<usize> = (1..=nm)
            .map(|j| (0..t).rev().find(|&p| at(j, p) != 0.0).map_or(0, |p| p + 1))
            .collect();
        let used: usize = start.iter().map(|s| nm + 1 - s).sum();
        if 5 * used > 4 * nm * t {
            return None;
        }
        let runs = |keys: &[usize]| {
            let mut out = Vec::new();
            let mut a = 0;
            for b in 1..=keys.len() {
                if b == keys.len() || keys[b] != keys[a] {
                    out.push((a, b, keys[a]));
                    a = b;
                }
            }
            out
        };
        let up = runs(&start)
            .into_iter()
            .map(|(e0, e1, s)| {
                let block = (s..=nm)
                    .flat_map(|j| (e0..e1).map(move |p| at(j, p)))
                    .collect();
                (e0, e1, s, block)
            })
            .collect();
        let kappa = runs(&end)
            .into_iter()
            .map(|(a, b, e)| {
                let (j0, j1) = (a + 1, b + 1);
                let block = (0..e)
                    .flat_map(|p| (j0..j1).map(move |j| at(j, p)))
                    .collect();
                (j0, j1, e, block)
            })
            .collect();
        Some(Self {
            up,
            bias: w[..t].to_vec(),
            kappa,
        })
    }

    /// `up = act W` (`act`: `ld x (nm + 1)`, column 0 the bias' ones, or zeros for `dM/dt`
    /// when `with_bias` is false).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn apply<const WIDE: bool, const FMA: bool>(
        &self,
        isa: Isa<WIDE, FMA>,
        up: &mut [f64],
        act: &[f64],
        ld: usize,
        nm: usize,
        with_bias: bool,
    ) {
        for (e0, e1, s, block) in &self.up {
            let dst = &mut up[e0 * ld..e1 * ld];
            if *s <= nm {
                gemm(
                    isa,
                    dst,
                    &act[s * ld..(nm + 1) * ld],
                    block,
                    ld,
                    nm + 1 - s,
                    e1 - e0,
                );
            } else {
                dst.fill(0.0);
            }
            if with_bias {
                for (e, col) in (*e0..*e1).zip(dst.chunks_exact_mut(ld)) {
                    let b = self.bias[e];
                    col.iter_mut().for_each(|v| *v += b);
                }
            }
        }
    }

    /// `kappa_j = sum_p W_(1 + j) p rho_p` (`kappa`: `ld x nm`, `rho`: `ld x t`).
    #[inline(always)]
    fn kappa<const WIDE: bool, const FMA: bool>(
        &self,
        isa: Isa<WIDE, FMA>,
        kappa: &mut [f64],
        rho: &[f64],
        ld: usize,
    ) {
        for (j0, j1, e, block) in &self.kappa {
            let dst = &mut kappa[(j0 - 1) * ld..(j1 - 1) * ld];
            if *e > 0 {
                gemm(isa, dst, &rho[..e * ld], block, ld, *e, j1 - j0);
            } else {
                dst.fill(0.0);
            }
        }
    }
}

/// Per-model constants of the batched evaluation, computed when the model is built.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Prepared {
    m: LayerPrep,
    c: LayerPrep,
    g: LayerPrep,
    /// The M^ network's neuron weights transposed, `tri x neurons` row-major: `kappa = rho W`.
    m_weights_t: Vec<f64>,
    /// The M-weights' blocks if they are sparse enough to pay.
    m_sparse: Option<SparseM>,
    /// The M^ layer's centres transposed, `dim x neurons` row-major: `V C^T`.
    m_centres_t: Vec<f64>,
}

impl Prepared {
    pub(super) fn new(p: &super::RbfParams) -> Self {
        let t = tri_len(p.dof);
        let (nm, dim) = (p.m_layer.neurons(), p.m_layer.dim);
        Self {
            m: LayerPrep::new(&p.m_layer),
            c: LayerPrep::new(&p.c_layer),
            g: LayerPrep::new(&p.g_layer),
            m_weights_t: transpose(&p.m_weights[t..], nm, t, 1.0),
            m_sparse: SparseM::new(&p.m_weights, nm, t),
            m_centres_t: transpose(&p.m_layer.centres, nm, dim, 1.0),
        }
    }
}

/// Activations of layer `h` for the inputs in `x` (column-major, `h.dim` columns of `ld`
/// rows): column 0 of `act` is the bias (ones), column `1 + j` neuron j. With `slope`, its
/// column j receives `2 psi_j'(r) / sigma_j^2` (`r` the scaled squared distance), the factor of
/// the input gradient. `xw` is working space for `ld x (dim + 1)` values.
///
/// Squared distances come from one matrix product, `|x'|^2 + |c'|^2 - 2 x' c'^T`: on inputs
/// normalised to about [-1, 1] this loses at most a few 1e-15 absolutely to cancellation
/// (clamped at zero), far below any model's error and the same for every state.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn activations_impl<const WIDE: bool, const FMA: bool>(
    isa: Isa<WIDE, FMA>,
    h: &HiddenLayer,
    prep: &LayerPrep,
    x: &[f64],
    ld: usize,
    act: &mut [f64],
    xw: &mut [f64],
    mut slope: Option<&mut [f64]>,
) {
    let (dim, nn) = (h.dim, h.neurons());
    let xw = &mut xw[..(dim + 1) * ld];
    let (xw, xn) = xw.split_at_mut(dim * ld);
    act[..ld].fill(1.0);
    if prep.per_neuron() {
        for run in &prep.runs {
            let k = run.dims.len();
            xn.fill(0.0);
            for (i, (&d, &w)) in run.dims.iter().zip(&run.w).enumerate() {
                for ((o, n), &xv) in xw[i * ld..(i + 1) * ld]
                    .iter_mut()
                    .zip(xn.iter_mut())
                    .zip(&x[d * ld..(d + 1) * ld])
                {
                    *o = w * xv;
                    *n += *o * *o;
                }
            }
            let cols = &mut act[(1 + run.j0) * ld..(1 + run.j1) * ld];
            if k > 0 {
                gemm(isa, cols, &xw[..k * ld], &run.cw_t, ld, k, run.j1 - run.j0);
            } else {
                cols.fill(0.0);
            }
            let slope = slope.as_deref_mut();
            finish_columns(h, run.j0, &run.cn, act, xn, slope, ld);
        }
        return;
    }
    xn.fill(0.0);
    for d in 0..dim {
        let w = h.input_weights.get(d).copied().unwrap_or(1.0);
        for ((o, n), &xv) in xw[d * ld..(d + 1) * ld]
            .iter_mut()
            .zip(xn.iter_mut())
            .zip(&x[d * ld..(d + 1) * ld])
        {
            *o = w * xv;
            *n += *o * *o;
        }
    }
    gemm(
        isa,
        &mut act[ld..(nn + 1) * ld],
        xw,
        &prep.cw_t,
        ld,
        dim,
        nn,
    );
    finish_columns(h, 0, &prep.cn, act, xn, slope, ld);
}

/// Turns the distance products of neurons `j0 .. j0 + cn.len()` (columns `1 + j` of `act`)
/// into activations, and their slopes' gradient factors into `slope` if given.
#[inline(always)]
fn finish_columns(
    h: &HiddenLayer,
    j0: usize,
    cn: &[f64],
    act: &mut [f64],
    xn: &[f64],
    mut slope: Option<&mut [f64]>,
    ld: usize,
) {
    for (j, &cn) in (j0..).zip(cn) {
        let col = &mut act[(1 + j) * ld..(2 + j) * ld];
        let inv = 1.0 / (h.spreads[j] * h.spreads[j]);
        for (o, n) in col.iter_mut().zip(xn.iter()) {
            *o = (*o + n + cn).max(0.0) * inv;
        }
        match slope.as_deref_mut() {
            None => match h.kernels[j] {
                Kernel::Gaussian => col.iter_mut().for_each(|o| *o = fastmath::exp(-0.5 * *o)),
                Kernel::InverseMultiquadric => col
                    .iter_mut()
                    .for_each(|o| *o = fastmath::inv_sqrt(1.0 + *o)),
                Kernel::InverseQuadratic => col.iter_mut().for_each(|o| *o = 1.0 / (1.0 + *o)),
            },
            Some(slope) => {
                let f = &mut slope[j * ld..(j + 1) * ld];
                let two = 2.0 * inv;
                match h.kernels[j] {
                    Kernel::Gaussian => {
                        for (o, fo) in col.iter_mut().zip(f.iter_mut()) {
                            let (a, sl) = Kernel::Gaussian.eval_with_slope(*o);
                            *o = a;
                            *fo = two * sl;
                        }
                    }
                    Kernel::InverseMultiquadric => {
                        for (o, fo) in col.iter_mut().zip(f.iter_mut()) {
                            let (a, sl) = Kernel::InverseMultiquadric.eval_with_slope(*o);
                            *o = a;
                            *fo = two * sl;
                        }
                    }
                    Kernel::InverseQuadratic => {
                        for (o, fo) in col.iter_mut().zip(f.iter_mut()) {
                            let (a, sl) = Kernel::InverseQuadratic.eval_with_slope(*o);
                            *o = a;
                            *fo = two * sl;
                        }
                    }
                }
            }
        }
    }
}

/// Splits `buf` into consecutive pieces of the given lengths.
fn carve<const K: usize>(mut buf: &mut [f64], lens: [usize; K]) -> [&mut [f64]; K] {
    lens.map(|len| {
        let (head, tail) = std::mem::take(&mut buf).split_at_mut(len);
        buf = tail;
        head
    })
}

/// `wh_d = w_d^2 / half_d`: layer `h`'s activation gradient with respect to `q_d` is
/// `grad_jd = f_j wh_d (x_d - c_jd)` (`f_j = 2 psi_j' / sigma_j^2`, the chain rule through
/// the input weights and the normalisation).
fn gradient_scales(h: &HiddenLayer, half: &[f64]) -> [f64; super::MAX_DOF] {
    let mut wh = [0.0; super::MAX_DOF];
    for (d, (wh, half)) in wh.iter_mut().zip(half).enumerate() {
        let w = h.input_weights.get(d).copied().unwrap_or(1.0);
        *wh = w * w / half;
    }
    wh
}

/// `dst_d = offset_d + scale sum_j k_j grad_jd` for `g_j = k_j f_j` (column j of `g`, `ld`
/// rows) and `sg = sum_j g_j`, as `offset_d + scale wh_d (x_d sg - (g C)_d)`: one product with
/// the layer's centres instead of every gradient. With weights per neuron the same run by run
/// over each run's inputs (`tmp`: `ld x (dim + 1)` working space; `sg` unused).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn contract_gradients<const WIDE: bool, const FMA: bool>(
    isa: Isa<WIDE, FMA>,
    h: &HiddenLayer,
    prep: &LayerPrep,
    wh: &[f64],
    half: &[f64],
    xq: &[f64],
    g: &[f64],
    sg: &[f64],
    ld: usize,
    scale: f64,
    offset: &[f64],
    dst: &mut [f64],
    tmp: &mut [f64],
) {
    let n = h.dim;
    if prep.per_neuron() {
        for d in 0..n {
            dst[d * ld..(d + 1) * ld].fill(offset[d]);
        }
        for run in &prep.runs {
            let (k, len) = (run.dims.len(), run.j1 - run.j0);
            if k == 0 {
                continue;
            }
            let gr = &g[run.j0 * ld..run.j1 * ld];
            let (t, sgr) = tmp[..(k + 1) * ld].split_at_mut(k * ld);
            sgr.fill(0.0);
            for col in gr.chunks_exact(ld) {
                for (s, v) in sgr.iter_mut().zip(col) {
                    *s += v;
                }
            }
            gemm(isa, t, gr, &run.c, ld, len, k);
            for (i, (&d, &w)) in run.dims.iter().zip(&run.w).enumerate() {
                let f = scale * w * w / half[d];
                let x = &xq[d * ld..(d + 1) * ld];
                for (((o, x), s), tv) in dst[d * ld..(d + 1) * ld]
                    .iter_mut()
                    .zip(x)
                    .zip(sgr.iter())
                    .zip(&t[i * ld..(i + 1) * ld])
                {
                    *o += f * (x * s - tv);
                }
            }
        }
        return;
    }
    gemm(isa, dst, g, &h.centres, ld, h.neurons(), n);
    for d in 0..n {
        let (f, o0) = (scale * wh[d], offset[d]);
        let x = &xq[d * ld..(d + 1) * ld];
        for ((o, x), sg) in dst[d * ld..(d + 1) * ld].iter_mut().zip(x).zip(sg) {
            *o = o0 + f * (x * sg - *o);
        }
    }
}

/// Per-state lengths of a block's arrays, in [`carve`] order: `xq`, `xc`, `xw`, `act_g`,
/// `slope_g`, `act_m`, `slope_m`, `adot`, `kappa`, `rho`, `up`, `updot`, `act_c`, `cm`, `v`,
/// `aux` (two columns), `extra`, `out`.
fn block_lens(m: &RbfModel) -> [usize; 18] {
    let p = &m.p;
    let n = p.dof;
    let t = tri_len(n);
    let (nm, nc, ng) = (
        p.m_layer.neurons(),
        p.c_layer.neurons(),
        p.g_layer.neurons(),
    );
    [
        n,
        2 * n,
        2 * n + 1,
        ng + 1,
        match p.gravity {
            Gravity::Network => 0,
            Gravity::Potential => ng,
        },
        nm + 1,
        nm,
        nm + 1,
        nm,
        t,
        t,
        t,
        nc + 1,
        n * n,
        // `v`, and the runs' working space of `contract_gradients` (`n + 1`).
        2 * n,
        2,
        n,
        n,
    ]
}

impl RbfModel {
    /// Torques of `len` states in joint-major layout (see
    /// [`InverseDynamics::inverse_dynamics_batch`](crate::dynamics::InverseDynamics)); with
    /// `portable`, on the portable kernels whatever the CPU has (for tests).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn batch(
        &self,
        len: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
        portable: bool,
    ) {
        let n = self.p.dof;
        assert!(
            q.len() >= n * len
                && qd.len() >= n * len
                && qdd.len() >= n * len
                && tau.len() >= n * len,
            "inverse_dynamics_batch: slices shorter than dof * len"
        );
        let per_state: usize = block_lens(self).iter().sum();
        let need = per_state * CHUNK.min(len).next_multiple_of(PAD);
        if scratch.len() < need {
            scratch.resize(need, 0.0);
        }
        let mut s0 = 0;
        while s0 < len {
            let s = CHUNK.min(len - s0);
            let ld = s.next_multiple_of(PAD);
            if portable {
                self.block_impl(Isa::PORTABLE, len, s0, s, q, qd, qdd, scratch);
            } else {
                self.block(len, s0, s, q, qd, qdd, scratch);
            }
            // `out` is the last array of the block.
            let out = &scratch[(per_state - n) * ld..per_state * ld];
            for i in 0..n {
                tau[i * len + s0..i * len + s0 + s].copy_from_slice(&out[i * ld..i * ld + s]);
            }
            s0 += s;
        }
    }

    /// One block of `s` states starting at state `s0`; the torques land in the scratch's
    /// `out` array (`ld x n`, column-major, `ld` = `s` rounded up to [`PAD`]). Compiled for
    /// the widest vectors the CPU has. The element-wise loops perform the same IEEE operations
    /// in every lane as scalar code; the matrix products use fused multiply-adds where the CPU
    /// has them, so results agree across CPUs to round-off and are reproducible on one.
    #[allow(clippy::too_many_arguments)]
    fn block(
        &self,
        len: usize,
        s0: usize,
        s: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        scratch: &mut [f64],
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY (both): the CPU supports AVX-512F and FMA, checked just above.
                let isa = unsafe { Isa::<true, true>::assume() };
                unsafe { self.block_avx512(isa, len, s0, s, q, qd, qdd, scratch) };
                return;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY (both): the CPU supports AVX2 and FMA, checked just above.
                let isa = unsafe { Isa::<false, true>::assume() };
                unsafe { self.block_avx2(isa, len, s0, s, q, qd, qdd, scratch) };
                return;
            }
        }
        self.block_impl(Isa::PORTABLE, len, s0, s, q, qd, qdd, scratch)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    #[allow(clippy::too_many_arguments)]
    fn block_avx512(
        &self,
        isa: Isa<true, true>,
        len: usize,
        s0: usize,
        s: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        scratch: &mut [f64],
    ) {
        self.block_impl(isa, len, s0, s, q, qd, qdd, scratch)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    fn block_avx2(
        &self,
        isa: Isa<false, true>,
        len: usize,
        s0: usize,
        s: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        scratch: &mut [f64],
    ) {
        self.block_impl(isa, len, s0, s, q, qd, qdd, scratch)
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn block_impl<const WIDE: bool, const FMA: bool>(
        &self,
        isa: Isa<WIDE, FMA>,
        len: usize,
        s0: usize,
        s: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        scratch: &mut [f64],
    ) {
        let p = &self.p;
        let n = p.dof;
        let t = tri_len(n);
        // Rows per column: the states, padded for the products. Padding rows hold zeros on
        // input and never reach a real row.
        let ld = s.next_multiple_of(PAD);
        let lens = block_lens(self).map(|k| k * ld);
        let total: usize = lens.iter().sum();
        let [
            xq,
            xc,
            xw,
            act_g,
            slope_g,
            act_m,
            slope,
            adot,
            kappa,
            rho,
            up,
            updot,
            act_c,
            cm,
            v,
            aux,
            extra,
            out,
        ] = carve(&mut scratch[..total], lens);
        // Joint i's values of this block in a joint-major input.
        let col = |i: usize| i * len + s0..i * len + s0 + s;

        // 1. Normalised inputs.
        let norm = &p.normalisation;
        for i in 0..n {
            let (c, h, sc) = (norm.q_centre[i], norm.q_half_range[i], norm.qd_scale[i]);
            for (k, (&qv, &qdv)) in q[col(i)].iter().zip(&qd[col(i)]).enumerate() {
                let x = (qv - c) / h;
                xq[i * ld + k] = x;
                xc[i * ld + k] = x;
                xc[(n + i) * ld + k] = qdv / sc;
            }
            xq[i * ld + s..(i + 1) * ld].fill(0.0);
            xc[i * ld + s..(i + 1) * ld].fill(0.0);
            xc[(n + i) * ld + s..(n + i + 1) * ld].fill(0.0);
        }

        // 2.-3. G^ straight into the output.
        let half = &norm.q_half_range;
        match p.gravity {
            Gravity::Network => {
                let ng = p.g_layer.neurons() + 1;
                activations_impl(isa, &p.g_layer, &self.prep.g, xq, ld, act_g, xw, None);
                gemm(isa, out, act_g, &p.g_weights, ld, ng, n);
            }
            Gravity::Potential => {
                // G_d = g0_d + sum_j w_j grad_jd.
                let h = &p.g_layer;
                activations_impl(isa, h, &self.prep.g, xq, ld, act_g, xw, Some(slope_g));
                let sg = &mut aux[ld..2 * ld];
                sg.fill(0.0);
                for (j, w) in p.g_weights[n..].iter().enumerate() {
                    for (g, sg) in slope_g[j * ld..(j + 1) * ld].iter_mut().zip(sg.iter_mut()) {
                        *g *= w;
                        *sg += *g;
                    }
                }
                let wh = gradient_scales(h, half);
                let g0 = &p.g_weights[..n];
                let prep = &self.prep.g;
                contract_gradients(
                    isa, h, prep, &wh, half, xq, slope_g, sg, ld, 1.0, g0, out, v,
                );
            }
        }

        // M^ qdd (and the Christoffel terms).
        let nm = p.m_layer.neurons();
        match p.coriolis {
            Coriolis::Network => {
                activations_impl(isa, &p.m_layer, &self.prep.m, xq, ld, act_m, xw, None);
                match &self.prep.m_sparse {
                    Some(sp) => sp.apply(isa, up, act_m, ld, nm, true),
                    None => gemm(isa, up, act_m, &p.m_weights, ld, nm + 1, t),
                }
                for i in 0..n {
                    let o = &mut out[i * ld..i * ld + s];
                    for k in 0..n {
                        let u = &up[self.tri[i * n + k] * ld..][..s];
                        for ((o, u), a) in o.iter_mut().zip(u).zip(&qdd[col(k)]) {
                            *o += u * a;
                        }
                    }
                }
            }
            Coriolis::Christoffel => {
                let h = &p.m_layer;
                activations_impl(isa, h, &self.prep.m, xq, ld, act_m, xw, Some(slope));
                // rho_p = (1 or 2) qd_a qd_b over the upper triangle.
                let mut at = 0;
                for a in 0..n {
                    for b in a..n {
                        let f = if a == b { 1.0 } else { 2.0 };
                        let r = &mut rho[at * ld..(at + 1) * ld];
                        for ((r, x), y) in r.iter_mut().zip(&qd[col(a)]).zip(&qd[col(b)]) {
                            *r = f * x * y;
                        }
                        r[s..].fill(0.0);
                        at += 1;
                    }
                }
                // kappa_j = sum_p W_(1 + j) p rho_p, then g_j = f_j kappa_j in place.
                match &self.prep.m_sparse {
                    Some(sp) => sp.kappa(isa, kappa, rho, ld),
                    None => gemm(isa, kappa, rho, &self.prep.m_weights_t, ld, t, nm),
                }
                let (u, sg) = aux.split_at_mut(ld);
                sg.fill(0.0);
                for j in 0..nm {
                    let f = &slope[j * ld..(j + 1) * ld];
                    for ((g, f), sg) in kappa[j * ld..(j + 1) * ld]
                        .iter_mut()
                        .zip(f)
                        .zip(sg.iter_mut())
                    {
                        *g *= f;
                        *sg += *g;
                    }
                }
                // With grad_jd = f_j wh_d (x_d - c_jd) ([`gradient_scales`]) and V_d = wh_d qd_d:
                // adot_j = grad_j . qd = f_j (V . x - (V C^T)_j), and
                // extra_d = -1/2 sum_j grad_jd kappa_j = -1/2 wh_d (x_d sum_j g_j - (g C)_d).
                let wh = gradient_scales(h, half);
                let prep = &self.prep.m;
                u.fill(0.0);
                adot[..ld].fill(0.0);
                if prep.per_neuron() {
                    // Run by run: adot_j = f_j (u - (V C^T)_j) over the run's inputs.
                    for run in &prep.runs {
                        let (k, len) = (run.dims.len(), run.j1 - run.j0);
                        let cols = &mut adot[(1 + run.j0) * ld..(1 + run.j1) * ld];
                        if k == 0 {
                            cols.fill(0.0);
                            continue;
                        }
                        let (vr, u) = v[..(k + 1) * ld].split_at_mut(k * ld);
                        u.fill(0.0);
                        for (i, (&d, &w)) in run.dims.iter().zip(&run.w).enumerate() {
                            let whd = w * w / half[d];
                            let vd = &mut vr[i * ld..(i + 1) * ld];
                            for (((vd, u), qd), x) in vd
                                .iter_mut()
                                .zip(u.iter_mut())
                                .zip(&qd[col(d)])
                                .zip(&xq[d * ld..(d + 1) * ld])
                            {
                                *vd = whd * qd;
                                *u += *vd * x;
                            }
                            vd[s..].fill(0.0);
                        }
                        gemm(isa, cols, &vr[..k * ld], &run.c_t, ld, k, len);
                        for (jj, cj) in cols.chunks_exact_mut(ld).enumerate() {
                            let f = &slope[(run.j0 + jj) * ld..(run.j0 + jj + 1) * ld];
                            for ((a, f), u) in cj.iter_mut().zip(f).zip(u.iter()) {
                                *a = f * (u - *a);
                            }
                        }
                    }
                } else {
                    for d in 0..n {
                        let vd = &mut v[d * ld..(d + 1) * ld];
                        for (((vd, u), qd), x) in vd
                            .iter_mut()
                            .zip(u.iter_mut())
                            .zip(&qd[col(d)])
                            .zip(&xq[d * ld..(d + 1) * ld])
                        {
                            *vd = wh[d] * qd;
                            *u += *vd * x;
                        }
                        vd[s..].fill(0.0);
                    }
                    gemm(isa, &mut adot[ld..], v, &self.prep.m_centres_t, ld, n, nm);
                    for j in 0..nm {
                        let f = &slope[j * ld..(j + 1) * ld];
                        for ((a, f), u) in adot[(1 + j) * ld..(2 + j) * ld]
                            .iter_mut()
                            .zip(f)
                            .zip(u.iter())
                        {
                            *a = f * (u - *a);
                        }
                    }
                }
                let zero = [0.0; super::MAX_DOF];
                let tmp = &mut v[..(n + 1) * ld];
                contract_gradients(
                    isa, h, prep, &wh, half, xq, kappa, sg, ld, -0.5, &zero, extra, tmp,
                );
                match &self.prep.m_sparse {
                    Some(sp) => {
                        sp.apply(isa, up, act_m, ld, nm, true);
                        sp.apply(isa, updot, adot, ld, nm, false);
                    }
                    None => {
                        gemm(isa, up, act_m, &p.m_weights, ld, nm + 1, t);
                        gemm(isa, updot, adot, &p.m_weights, ld, nm + 1, t);
                    }
                }
                for i in 0..n {
                    let o = &mut out[i * ld..i * ld + s];
                    for k in 0..n {
                        let pk = self.tri[i * n + k];
                        let u = &up[pk * ld..pk * ld + s];
                        let ud = &updot[pk * ld..pk * ld + s];
                        let a = &qdd[col(k)];
                        let v = &qd[col(k)];
                        for m in 0..s {
                            o[m] += u[m] * a[m] + ud[m] * v[m];
                        }
                    }
                    for (o, e) in o.iter_mut().zip(&extra[i * ld..i * ld + s]) {
                        *o += e;
                    }
                }
            }
        }

        // C^ qd: the network (a residual in the Christoffel form), and the friction extension.
        let nc = p.c_layer.neurons() + 1;
        activations_impl(isa, &p.c_layer, &self.prep.c, xc, ld, act_c, xw, None);
        gemm(isa, cm, act_c, &p.c_weights, ld, nc, n * n);
        for i in 0..n {
            let o = &mut out[i * ld..i * ld + s];
            for k in 0..n {
                let c = &cm[(i * n + k) * ld..(i * n + k) * ld + s];
                for ((o, c), v) in o.iter_mut().zip(c).zip(&qd[col(k)]) {
                    *o += c * v;
                }
            }
            if !p.friction.is_empty() {
                for k in 0..n {
                    let fk = p.friction[i * n + k];
                    for (o, v) in o.iter_mut().zip(&qd[col(k)]) {
                        *o += fk * sign(*v);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{Coriolis, Gravity, RbfModel, RbfParams};
    use crate::dynamics::InverseDynamics;
    use crate::identify::model::{ModelBody, ModelDocument};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn fixture() -> RbfModel {
        let doc = ModelDocument::from_json(include_str!(
            "../../../fixtures/models/food-robot-6dof.json"
        ))
        .expect("fixture model");
        match doc.model {
            ModelBody::Rbf(m) => *m,
            _ => panic!("the fixture is an RBF model"),
        }
    }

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

    fn check(model: &RbfModel, len: usize) {
        let n = model.dof();
        let [q, qd, qdd] = states(n, len, len as u64);
        let mut tau = vec![f64::NAN; n * len];
        let mut scratch = Vec::new();
        model.inverse_dynamics_batch(len, &q, &qd, &qdd, &mut tau, &mut scratch);
        let (mut a, mut b, mut c, mut t) = (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for s in 0..len {
            for i in 0..n {
                a[i] = q[i * len + s];
                b[i] = qd[i * len + s];
                c[i] = qdd[i * len + s];
            }
            model.inverse_dynamics(&a, &b, &c, &mut t);
            for i in 0..n {
                let got = tau[i * len + s];
                assert!(
                    (got - t[i]).abs() <= 1e-12 * (1.0 + t[i].abs()),
                    "len {len}, state {s}, joint {i}: batch {got} vs scalar {}",
                    t[i]
                );
            }
        }
    }

    #[test]
    fn batch_agrees_with_the_scalar_path_christoffel() {
        let m = fixture();
        assert_eq!(m.params().coriolis, Coriolis::Christoffel);
        for len in [
            1,
            5,
            36,
            super::CHUNK,
            super::CHUNK + 1,
            3 * super::CHUNK + 17,
        ] {
            check(&m, len);
        }
    }

    /// The fixture with `G^` in the given form (random weights of the right shape for the
    /// other form).
    fn with_gravity(gravity: Gravity) -> RbfModel {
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
        RbfModel::try_from(p).expect("valid model")
    }

    #[test]
    fn batch_agrees_with_the_scalar_path_for_both_gravity_forms() {
        for gravity in [Gravity::Network, Gravity::Potential] {
            let m = with_gravity(gravity);
            for len in [1, 9, super::CHUNK + 5] {
                check(&m, len);
            }
        }
        let mut p: RbfParams = with_gravity(Gravity::Potential).into();
        p.g_layer.input_weights.clear();
        check(&RbfModel::try_from(p).expect("valid model"), 40);
    }

    /// Gives every neuron of `h` its own input weights (some exactly zero, as the chain
    /// structure's are).
    fn per_neuron(h: &mut super::HiddenLayer, seed: u64) {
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

    #[test]
    fn batch_agrees_with_the_scalar_path_with_weights_per_neuron() {
        for gravity in [Gravity::Network, Gravity::Potential] {
            let mut p: RbfParams = with_gravity(gravity).into();
            per_neuron(&mut p.m_layer, 3);
            per_neuron(&mut p.g_layer, 4);
            let m = RbfModel::try_from(p).expect("valid model");
            assert!(m.params().m_layer.per_neuron_weights());
            for len in [1, 9, super::CHUNK + 5] {
                check(&m, len);
            }
        }
        let mut p: RbfParams = with_gravity(Gravity::Network).into();
        p.coriolis = Coriolis::Network;
        per_neuron(&mut p.m_layer, 5);
        per_neuron(&mut p.c_layer, 6);
        check(&RbfModel::try_from(p).expect("valid model"), 40);
    }

    /// M-weights zero in blocks (entry `p` from neuron `start(p)` on; neuron 3 serves nothing;
    /// entries 18.. only the bias): the batched path skips them and still agrees.
    #[test]
    fn batch_agrees_with_the_scalar_path_with_sparse_m_weights() {
        for coriolis in [Coriolis::Christoffel, Coriolis::Network] {
            let mut p: RbfParams = fixture().into();
            p.coriolis = coriolis;
            let (nm, t) = (p.m_layer.neurons(), super::tri_len(p.dof));
            for j in 1..=nm {
                for e in 0..t {
                    let start = [1, 1, 9, 9, 9, 30, 30, 50][e.min(7)];
                    if j < start || j == 3 || e >= 18 {
                        p.m_weights[j * t + e] = 0.0;
                    }
                }
            }
            let m = RbfModel::try_from(p).expect("valid model");
            assert!(m.prep.m_sparse.is_some(), "the blocks pay");
            for len in [1, 9, super::CHUNK + 5] {
                check(&m, len);
            }
        }
    }

    #[test]
    fn batch_agrees_with_the_scalar_path_network_form_without_input_weights() {
        let mut p: RbfParams = with_gravity(Gravity::Network).into();
        p.coriolis = Coriolis::Network;
        p.m_layer.input_weights.clear();
        p.g_layer.input_weights.clear();
        p.friction.clear();
        let m = RbfModel::try_from(p).expect("valid model");
        for len in [1, 40, super::CHUNK + 3] {
            check(&m, len);
        }
    }

    /// The portable kernels (what a CPU without AVX2 and FMA runs) against the dispatched ones.
    #[test]
    fn portable_kernels_agree_with_the_vectorised_ones() {
        let m = fixture();
        let n = m.dof();
        let len = super::CHUNK + 21;
        let [q, qd, qdd] = states(n, len, 11);
        let (mut fast, mut slow) = (vec![0.0; n * len], vec![0.0; n * len]);
        let mut scratch = Vec::new();
        m.batch(len, &q, &qd, &qdd, &mut fast, &mut scratch, false);
        m.batch(len, &q, &qd, &qdd, &mut slow, &mut scratch, true);
        for (a, b) in fast.iter().zip(&slow) {
            assert!((a - b).abs() <= 1e-12 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }

    #[test]
    fn a_state_does_not_depend_on_its_neighbours_in_the_batch() {
        let m = fixture();
        let n = m.dof();
        let len = 200;
        let [q, qd, qdd] = states(n, len, 3);
        let mut all = vec![0.0; n * len];
        let mut scratch = Vec::new();
        m.inverse_dynamics_batch(len, &q, &qd, &qdd, &mut all, &mut scratch);
        // The last 50 states on their own.
        let tail = |v: &[f64]| -> Vec<f64> {
            (0..n)
                .flat_map(|i| v[i * len + 150..(i + 1) * len].to_vec())
                .collect()
        };
        let mut part = vec![0.0; n * 50];
        m.inverse_dynamics_batch(
            50,
            &tail(&q),
            &tail(&qd),
            &tail(&qdd),
            &mut part,
            &mut scratch,
        );
        assert_eq!(part, tail(&all));
    }
}
