//! The hidden layers on blocks of states: activations, their slopes, input gradients and time
//! derivatives. Used by the model's evaluation ([`super::eval`]) and by the least-squares
//! design matrix ([`super::fit`]), so both see the same activations.
//!
//! A block holds `ld` states column by column (state index fastest, `ld` a multiple of
//! [`PAD`](super::gemm::PAD)); column `d` of an input block is input `d` of every state.
//! Squared distances come from one matrix product, `|x'|^2 + |c'|^2 - 2 x' c'^T` (primes:
//! scaled by the input weights): on inputs normalised to about [-1, 1] this loses at most a few
//! 1e-15 absolutely to cancellation (clamped at zero), far below any model's error and the same
//! for every state. The kernel is fixed per neuron, so the element-wise loops run over all
//! states of a column and vectorise ([`fastmath`] is branch-free).

use super::fastmath;
use super::gemm::{Isa, gemm};
use super::model::{Accuracy, HiddenLayer, Kernel};

/// The product kernels and the rows of a block: every product of a block goes through it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Ctx<const WIDE: bool, const FMA: bool> {
    pub isa: Isa<WIDE, FMA>,
    /// Rows per column (the states, padded).
    pub ld: usize,
    /// How the kernels are evaluated.
    pub accuracy: Accuracy,
}

impl<const WIDE: bool, const FMA: bool> Ctx<WIDE, FMA> {
    /// `c = a b` for `a` of `k` columns and `b` a `k x m` row-major constant.
    #[inline(always)]
    pub fn gemm(self, c: &mut [f64], a: &[f64], b: &[f64], k: usize, m: usize) {
        gemm(self.isa, c, a, b, self.ld, k, m);
    }

    /// `col = e^(-s/2)` for `s = max(col + n + cn, 0) inv`, in single precision
    /// ([`fastmath::single`]): on 16 lanes with AVX-512, 8 with AVX2, else as the compiler
    /// vectorises it.
    #[inline(always)]
    fn gaussians(self, col: &mut [f64], n: &[f64], cn: f64, inv: f64) {
        #[cfg(target_arch = "x86_64")]
        if WIDE {
            // SAFETY: `Isa<true, _>` proves AVX-512F and FMA; columns are `ld` long, a
            // multiple of 8, and so is `n`.
            unsafe { fastmath::single::gaussians_avx512(col, &n[..col.len()], cn, inv) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if FMA {
            // SAFETY: `Isa<_, true>` proves AVX2 and FMA; columns are `ld` long, a multiple
            // of 8, and so is `n`.
            unsafe { fastmath::single::gaussians_avx2(col, &n[..col.len()], cn, inv) };
            return;
        }
        for (o, n) in col.iter_mut().zip(n) {
            let s = ((*o + n + cn).max(0.0) * inv) as f32;
            *o = f64::from(fastmath::single::exp(-0.5 * s));
        }
    }
}

/// `offset_d + scale * (...)`: how [`LayerPrep::contract_gradients`] lands in its output.
#[derive(Debug, Clone, Copy)]
pub(super) struct Affine<'a> {
    pub scale: f64,
    pub offset: &'a [f64],
}

/// Constants of one hidden layer for blocks of states, computed when a model (or a structure
/// to fit) is built.
///
/// With weights per neuron ([`HiddenLayer::per_neuron_weights`]) the layer is evaluated in
/// [`Run`]s of consecutive neurons sharing one weight vector (the chain form's groups), each
/// over the inputs of nonzero weight only.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct LayerPrep {
    pub dim: usize,
    pub neurons: usize,
    /// `1 / sigma_j^2`.
    inv_s2: Vec<f64>,
    kernels: Vec<Kernel>,
    /// The layer's input weights (ones if it has none; unused with weights per neuron).
    w: Vec<f64>,
    /// `wh_d = w_d^2 / half_d`: the activation gradient with respect to `q_d` is
    /// `grad_jd = f_j wh_d (x_d - c_jd)` (`f_j = 2 psi_j' / sigma_j^2`, the chain rule
    /// through the input weights and the normalisation).
    wh: Vec<f64>,
    /// `-2 w_d c_jd` (weighted centres), `dim x neurons` row-major: the right factor of the
    /// distance product.
    cw_t: Vec<f64>,
    /// `|c'_j|^2`.
    cn: Vec<f64>,
    /// The centres, `neurons x dim` and `dim x neurons` row-major.
    centres: Vec<f64>,
    centres_t: Vec<f64>,
    /// `w_jd^2 / half_d` of every neuron, `neurons x dim` row-major.
    grad_scale: Vec<f64>,
    /// Per neuron: the runs (empty otherwise).
    runs: Vec<Run>,
}

/// Neurons `j0..j1` of a layer with weights per neuron that share one weight vector.
#[derive(Debug, Clone, PartialEq)]
struct Run {
    j0: usize,
    j1: usize,
    /// The inputs of nonzero weight, their weights and `w_d^2 / half_d`.
    dims: Vec<usize>,
    w: Vec<f64>,
    wh: Vec<f64>,
    /// `-2 w_d c_jd` over `dims`, `k x len` row-major, and `|c'_j|^2`.
    cw_t: Vec<f64>,
    cn: Vec<f64>,
    /// The centres over `dims`, `len x k` and `k x len` row-major.
    c: Vec<f64>,
    c_t: Vec<f64>,
}

/// `f a^T` of a row-major `rows x cols` matrix, row-major `cols x rows`.
pub(super) fn transpose(a: &[f64], rows: usize, cols: usize, f: f64) -> Vec<f64> {
    (0..cols)
        .flat_map(|c| (0..rows).map(move |r| f * a[r * cols + c]))
        .collect()
}

/// `half_d` of input `d`: the position inputs' half ranges (inputs beyond them, the velocity
/// half of the C layer's, are never differentiated).
fn half_of(half: &[f64], d: usize) -> f64 {
    half.get(d).copied().unwrap_or(1.0)
}

impl Run {
    fn new(h: &HiddenLayer, half: &[f64], j0: usize, j1: usize) -> Self {
        let dim = h.dim;
        let weights = &h.input_weights[j0 * dim..(j0 + 1) * dim];
        let dims: Vec<usize> = (0..dim).filter(|&d| weights[d] != 0.0).collect();
        let w: Vec<f64> = dims.iter().map(|&d| weights[d]).collect();
        let wh = dims
            .iter()
            .zip(&w)
            .map(|(&d, w)| w * w / half_of(half, d))
            .collect();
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
            wh,
        }
    }
}

impl LayerPrep {
    /// The constants of layer `h` whose position inputs have the half ranges `half`.
    pub fn new(h: &HiddenLayer, half: &[f64]) -> Self {
        let (dim, nn) = (h.dim, h.neurons());
        let w: Vec<f64> = (0..dim)
            .map(|d| h.input_weights.get(d).copied().unwrap_or(1.0))
            .collect();
        let wh = (0..dim).map(|d| w[d] * w[d] / half_of(half, d)).collect();
        let grad_scale = (0..nn * dim)
            .map(|k| {
                let (j, d) = (k / dim, k % dim);
                let wd = h.weights_of(j).map_or(1.0, |w| w[d]);
                wd * wd / half_of(half, d)
            })
            .collect();
        let mut prep = Self {
            dim,
            neurons: nn,
            inv_s2: h.spreads.iter().map(|s| 1.0 / (s * s)).collect(),
            kernels: h.kernels.clone(),
            wh,
            cw_t: Vec::new(),
            cn: Vec::new(),
            centres: h.centres.clone(),
            centres_t: transpose(&h.centres, nn, dim, 1.0),
            grad_scale,
            runs: Vec::new(),
            w,
        };
        if h.per_neuron_weights() {
            let same = |a: usize, b: usize| {
                h.input_weights[a * dim..(a + 1) * dim] == h.input_weights[b * dim..(b + 1) * dim]
            };
            let mut j0 = 0;
            for j in 1..=nn {
                if j == nn || !same(j0, j) {
                    prep.runs.push(Run::new(h, half, j0, j));
                    j0 = j;
                }
            }
            return prep;
        }
        let cw: Vec<f64> = h
            .centres
            .iter()
            .enumerate()
            .map(|(k, c)| prep.w[k % dim] * c)
            .collect();
        prep.cn = cw
            .chunks_exact(dim)
            .map(|c| c.iter().map(|v| v * v).sum())
            .collect();
        prep.cw_t = transpose(&cw, nn, dim, -2.0);
        prep
    }

    fn per_neuron(&self) -> bool {
        !self.runs.is_empty()
    }

    /// Activations for the inputs in `x` (`dim` columns): column 0 of `act` is the bias
    /// (ones), column `1 + j` neuron j. With `slope`, its column j receives
    /// `f_j = 2 psi_j'(r) / sigma_j^2` (`r` the scaled squared distance), the factor of the
    /// input gradient. `xw` is working space for `dim + 1` columns.
    #[inline(always)]
    pub fn activations<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        x: &[f64],
        act: &mut [f64],
        xw: &mut [f64],
        mut slope: Option<&mut [f64]>,
    ) {
        let (dim, nn, ld) = (self.dim, self.neurons, ctx.ld);
        let xw = &mut xw[..(dim + 1) * ld];
        let (xw, xn) = xw.split_at_mut(dim * ld);
        act[..ld].fill(1.0);
        if self.per_neuron() {
            for run in &self.runs {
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
                    ctx.gemm(cols, &xw[..k * ld], &run.cw_t, k, run.j1 - run.j0);
                } else {
                    cols.fill(0.0);
                }
                self.finish(ctx, run.j0, &run.cn, act, xn, slope.as_deref_mut());
            }
            return;
        }
        xn.fill(0.0);
        for (d, &w) in self.w.iter().enumerate() {
            for ((o, n), &xv) in xw[d * ld..(d + 1) * ld]
                .iter_mut()
                .zip(xn.iter_mut())
                .zip(&x[d * ld..(d + 1) * ld])
            {
                *o = w * xv;
                *n += *o * *o;
            }
        }
        ctx.gemm(&mut act[ld..(nn + 1) * ld], xw, &self.cw_t, dim, nn);
        self.finish(ctx, 0, &self.cn, act, xn, slope);
    }

    /// Turns the distance products of neurons `j0 .. j0 + cn.len()` (columns `1 + j` of `act`)
    /// into activations, and their slopes' gradient factors into `slope` if given.
    ///
    /// With [`Accuracy::Single`] the Gaussians (most neurons of a trained model) are
    /// evaluated in single precision, the other kernels as with [`Accuracy::Full`].
    #[inline(always)]
    fn finish<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        j0: usize,
        cn: &[f64],
        act: &mut [f64],
        xn: &[f64],
        mut slope: Option<&mut [f64]>,
    ) {
        let ld = ctx.ld;
        for (j, &cn) in (j0..).zip(cn) {
            let col = &mut act[(1 + j) * ld..(2 + j) * ld];
            let inv = self.inv_s2[j];
            let kernel = self.kernels[j];
            if ctx.accuracy == Accuracy::Single && kernel == Kernel::Gaussian {
                ctx.gaussians(col, xn, cn, inv);
                // psi' = -psi / 2, so 2 psi' / sigma^2 = -psi inv.
                if let Some(slope) = slope.as_deref_mut() {
                    for (f, a) in slope[j * ld..(j + 1) * ld].iter_mut().zip(col.iter()) {
                        *f = -inv * a;
                    }
                }
                continue;
            }
            for (o, n) in col.iter_mut().zip(xn.iter()) {
                *o = (*o + n + cn).max(0.0) * inv;
            }
            match slope.as_deref_mut() {
                None => match kernel {
                    Kernel::Gaussian => col.iter_mut().for_each(|o| *o = fastmath::exp(-0.5 * *o)),
                    Kernel::InverseMultiquadric => col
                        .iter_mut()
                        .for_each(|o| *o = fastmath::inv_sqrt(1.0 + *o)),
                    Kernel::InverseQuadratic => col.iter_mut().for_each(|o| *o = 1.0 / (1.0 + *o)),
                },
                Some(slope) => {
                    let f = &mut slope[j * ld..(j + 1) * ld];
                    let two = 2.0 * inv;
                    // One loop per kernel, so that each vectorises on its own.
                    macro_rules! with_slope {
                        ($k:expr) => {
                            for (o, fo) in col.iter_mut().zip(f.iter_mut()) {
                                let (a, sl) = $k.eval_with_slope(*o);
                                *o = a;
                                *fo = two * sl;
                            }
                        };
                    }
                    match kernel {
                        Kernel::Gaussian => with_slope!(Kernel::Gaussian),
                        Kernel::InverseMultiquadric => with_slope!(Kernel::InverseMultiquadric),
                        Kernel::InverseQuadratic => with_slope!(Kernel::InverseQuadratic),
                    }
                }
            }
        }
    }

    /// Neuron `j`'s gradient with respect to the positions, `grad_jd = f_j (w_jd^2 / half_d)
    /// (x_d - c_jd)`, into `out[..dim]`, for its slope factor `f` and inputs `x(d)`.
    #[inline]
    pub fn gradient(&self, j: usize, f: f64, x: impl Fn(usize) -> f64, out: &mut [f64]) {
        let dim = self.dim;
        let (scale, c) = (
            &self.grad_scale[j * dim..(j + 1) * dim],
            &self.centres[j * dim..(j + 1) * dim],
        );
        for d in 0..dim {
            out[d] = f * scale[d] * (x(d) - c[d]);
        }
    }

    /// `dst_d = offset_d + scale sum_j k_j grad_jd` for `g_j = k_j f_j` (column j of `g`), as
    /// `offset_d + scale wh_d (x_d sg - (g C)_d)` with `sg = sum_j g_j`: one product with the
    /// layer's centres instead of every gradient. With weights per neuron the same run by run
    /// over each run's inputs. `tmp`: working space for `dim + 1` columns.
    #[inline(always)]
    pub fn contract_gradients<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        x: &[f64],
        g: &[f64],
        to: Affine<'_>,
        dst: &mut [f64],
        tmp: &mut [f64],
    ) {
        let (n, ld) = (self.dim, ctx.ld);
        let column_sum = |cols: &[f64], sum: &mut [f64]| {
            sum.fill(0.0);
            for col in cols.chunks_exact(ld) {
                for (s, v) in sum.iter_mut().zip(col) {
                    *s += v;
                }
            }
        };
        if self.per_neuron() {
            for d in 0..n {
                dst[d * ld..(d + 1) * ld].fill(to.offset[d]);
            }
            for run in &self.runs {
                let (k, len) = (run.dims.len(), run.j1 - run.j0);
                if k == 0 {
                    continue;
                }
                let gr = &g[run.j0 * ld..run.j1 * ld];
                let (t, sgr) = tmp[..(k + 1) * ld].split_at_mut(k * ld);
                column_sum(gr, sgr);
                ctx.gemm(t, gr, &run.c, len, k);
                for (i, (&d, &wh)) in run.dims.iter().zip(&run.wh).enumerate() {
                    let f = to.scale * wh;
                    let x = &x[d * ld..(d + 1) * ld];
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
        let sg = &mut tmp[..ld];
        column_sum(&g[..self.neurons * ld], sg);
        ctx.gemm(dst, g, &self.centres, self.neurons, n);
        for d in 0..n {
            let (f, o0) = (to.scale * self.wh[d], to.offset[d]);
            let x = &x[d * ld..(d + 1) * ld];
            for ((o, x), sg) in dst[d * ld..(d + 1) * ld].iter_mut().zip(x).zip(sg.iter()) {
                *o = o0 + f * (x * sg - *o);
            }
        }
    }

    /// `d a_j / dt = grad_j . qd` into columns `1 + j` of `adot` (column 0, the bias's, is
    /// zero), from the slope factors `f` of [`activations`](Self::activations): with
    /// `V_d = wh_d qd_d`, `adot_j = f_j (V . x - (V C^T)_j)`. `tmp`: `dim + 1` columns.
    #[inline(always)]
    pub fn time_derivatives<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        x: &[f64],
        qd: &[f64],
        f: &[f64],
        adot: &mut [f64],
        tmp: &mut [f64],
    ) {
        let ld = ctx.ld;
        adot[..ld].fill(0.0);
        // `V` over the inputs `dims` (weights `wh`) into `v`, `V . x` into `u`.
        let load = |dims: &mut dyn Iterator<Item = (usize, f64)>, v: &mut [f64], u: &mut [f64]| {
            u.fill(0.0);
            for (i, (d, wh)) in dims.enumerate() {
                let vd = &mut v[i * ld..(i + 1) * ld];
                for (((vd, u), qd), x) in vd
                    .iter_mut()
                    .zip(u.iter_mut())
                    .zip(&qd[d * ld..(d + 1) * ld])
                    .zip(&x[d * ld..(d + 1) * ld])
                {
                    *vd = wh * qd;
                    *u += *vd * x;
                }
            }
        };
        let finish = |j0: usize, cols: &mut [f64], u: &[f64]| {
            for (jj, cj) in cols.chunks_exact_mut(ld).enumerate() {
                let f = &f[(j0 + jj) * ld..(j0 + jj + 1) * ld];
                for ((a, f), u) in cj.iter_mut().zip(f).zip(u) {
                    *a = f * (u - *a);
                }
            }
        };
        if self.per_neuron() {
            for run in &self.runs {
                let (k, len) = (run.dims.len(), run.j1 - run.j0);
                let cols = &mut adot[(1 + run.j0) * ld..(1 + run.j1) * ld];
                if k == 0 {
                    cols.fill(0.0);
                    continue;
                }
                let (v, u) = tmp[..(k + 1) * ld].split_at_mut(k * ld);
                load(
                    &mut run.dims.iter().copied().zip(run.wh.iter().copied()),
                    v,
                    u,
                );
                ctx.gemm(cols, v, &run.c_t, k, len);
                finish(run.j0, cols, u);
            }
            return;
        }
        let (n, nn) = (self.dim, self.neurons);
        let (v, u) = tmp[..(n + 1) * ld].split_at_mut(n * ld);
        load(&mut self.wh.iter().copied().enumerate(), v, u);
        let cols = &mut adot[ld..(nn + 1) * ld];
        ctx.gemm(cols, v, &self.centres_t, n, nn);
        finish(0, cols, u);
    }
}
