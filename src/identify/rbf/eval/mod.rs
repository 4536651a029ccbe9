//! The evaluation of (8): one path for every caller, many states through the three networks
//! as dense products.
//!
//! The planner evaluates whole populations (every whale at every quadrature node), so the model
//! is evaluated on blocks of up to [`CHUNK`] states at once; a single state
//! ([`InverseDynamics::inverse_dynamics`](crate::dynamics::InverseDynamics)) is the block of
//! one, and [`RbfModel::mass_matrix`] runs the first steps on it. Per block of `S` states
//! stored column by column (state index fastest, `S` padded to a multiple of 8 rows), in the
//! order `Eval::torques` takes them:
//!
//! 1. `Eval::load`: inputs normalised into `S x n` (`x_q`) and `S x 2n` (`[x_q, x_v]`) blocks,
//!    the velocities and accelerations copied beside them;
//! 2. `Eval::gravity`: `G^ = A_G W_G`, or for the potential form the contraction of the G
//!    layer's gradients with its weights, straight into the output;
//! 3. `Eval::mass`: the M layer's activations (with `2 psi'(r) / sigma^2` beside them for the
//!    Christoffel form) and the triangle of `M^ = A_M W_M`;
//! 4. `Eval::christoffel` (that form only): `kappa = rho W_M^T` (`rho_p = qd_a qd_b` over the
//!    triangle), whose contraction with the activation gradients gives
//!    `-1/2 d(qd^T M^ qd)/dq`, and `dM^/dt = Adot_M W_M`, with their torques;
//! 5. `Eval::inertia`: `M^ qdd`;
//! 6. `Eval::velocity`: `C^ qd = (A_C W_C) qd` (a residual in the Christoffel form) and the
//!    friction extension.
//!
//! The layers' work is in `activation`, the products in `gemm` (register tiles
//! over weights transposed once when the model is built, AVX-512 or AVX2 when present). A
//! state's torque depends on that state alone, not on its block, so a batch of one block that
//! would run on one core (a line search's single candidate) is split in two parts for two
//! threads (`split_point`), each with its own part of `scratch`. No allocation once
//! `scratch` has grown to one block's size.
//!
//! Two precisions, one code: the blocks, the layers' constants (`Prepared`) and the steps are
//! generic over `gemm::Real`, `f64` for every figure and difference, `f32` for ranking
//! candidates ([`Accuracy::Single`](super::Accuracy::Single): twice the lanes and half the memory per state, the inputs rounded on
//! the way in and the torques widened on the way out).
//!
//! A batch whose rows repeat its first row's positions and accelerations with other
//! velocities (a gradient's velocity differences, [`VelocityRows`](crate::dynamics::VelocityRows)) runs steps 1 to 3, which
//! read the positions alone, once on the first row's states, copies what steps 4 to 6 read of
//! them into a block of every row's states, and runs steps 4 to 6 on that block
//! (`RowsTorques`): the same arithmetic per state, so the same torques to the bit.

mod batch;

use super::activation::{Affine, Ctx, LayerPrep, transpose};
use super::gemm::Real;
use super::model::{Coriolis, Gravity, MAX_DOF, RbfModel, RbfParams, tri_len};
use crate::dynamics::{StateBatch, sign};

#[cfg(test)]
pub(super) use batch::split_point;
pub(super) use batch::with_scratch;

/// States per block: large enough for efficient products, small enough that a block's
/// working set (about 4 KiB per state for the reference model) stays in the L2 cache.
pub const CHUNK: usize = 128;

/// The block structure of sparse M-weights (such as [`Mass::Chain`](super::Mass::Chain)'s): entries whose
/// weights are nonzero only from some neuron on, and neurons that serve only a prefix of the
/// entries, so that `M^ = A W` and `kappa = rho W^T` skip the exact zeros (the products are
/// the same, as a skipped term is `0 * a` of a finite activation).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct SparseM<T = f64> {
    /// `(e0, e1, s, W[s.., e0..e1] row-major)`: entries `e0..e1` use activation columns
    /// `s ..` (`s >= 1`) besides the bias.
    up: Vec<(usize, usize, usize, Vec<T>)>,
    /// `W[0, ..]`, the bias row.
    bias: Vec<T>,
    /// `(j0, j1, end, W[j0..j1, ..end]^T row-major)`: neurons `j0..j1` (activation columns,
    /// `>= 1`) serve entries `..end` only.
    kappa: Vec<(usize, usize, usize, Vec<T>)>,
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

    /// The same blocks rounded to the precision `U`.
    fn cast<U: Real>(&self) -> SparseM<U> {
        let c = |v: &[f64]| v.iter().map(|&x| U::of(x)).collect::<Vec<U>>();
        let blocks = |b: &[(usize, usize, usize, Vec<f64>)]| {
            b.iter().map(|(a, z, e, w)| (*a, *z, *e, c(w))).collect()
        };
        SparseM {
            up: blocks(&self.up),
            bias: c(&self.bias),
            kappa: blocks(&self.kappa),
        }
    }
}

impl<T: Real> SparseM<T> {
    /// `up = act W` (`act`: `ld x (nm + 1)`, column 0 the bias' ones, or zeros for `dM/dt`
    /// when `with_bias` is false).
    #[inline(always)]
    fn apply<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        up: &mut [T],
        act: &[T],
        nm: usize,
        with_bias: bool,
    ) {
        let ld = ctx.ld;
        for (e0, e1, s, block) in &self.up {
            let dst = &mut up[e0 * ld..e1 * ld];
            if *s <= nm {
                ctx.gemm(dst, &act[s * ld..(nm + 1) * ld], block, nm + 1 - s, e1 - e0);
            } else {
                dst.fill(T::ZERO);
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
        ctx: Ctx<WIDE, FMA>,
        kappa: &mut [T],
        rho: &[T],
    ) {
        let ld = ctx.ld;
        for (j0, j1, e, block) in &self.kappa {
            let dst = &mut kappa[(j0 - 1) * ld..(j1 - 1) * ld];
            if *e > 0 {
                ctx.gemm(dst, &rho[..e * ld], block, *e, j1 - j0);
            } else {
                dst.fill(T::ZERO);
            }
        }
    }
}

/// Per-model constants of the evaluation in one precision, computed when the model is built:
/// the layers' constants and every output weight.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Prepared<T = f64> {
    pub m: LayerPrep<T>,
    pub c: LayerPrep<T>,
    pub g: LayerPrep<T>,
    /// The output weights and the friction extension, as in [`RbfParams`].
    m_weights: Vec<T>,
    c_weights: Vec<T>,
    g_weights: Vec<T>,
    friction: Vec<T>,
    /// The M^ network's neuron weights transposed, `tri x neurons` row-major: `kappa = rho W`.
    m_weights_t: Vec<T>,
    /// The M-weights' blocks if they are sparse enough to pay.
    pub m_sparse: Option<SparseM<T>>,
}

impl Prepared {
    pub fn new(p: &RbfParams) -> Self {
        let t = tri_len(p.dof);
        let nm = p.m_layer.neurons();
        let half = &p.normalisation.q_half_range;
        Self {
            m: LayerPrep::new(&p.m_layer, half),
            c: LayerPrep::new(&p.c_layer, half),
            g: LayerPrep::new(&p.g_layer, half),
            m_weights: p.m_weights.clone(),
            c_weights: p.c_weights.clone(),
            g_weights: p.g_weights.clone(),
            friction: p.friction.clone(),
            m_weights_t: transpose(&p.m_weights[t..], nm, t, 1.0),
            m_sparse: SparseM::new(&p.m_weights, nm, t),
        }
    }

    /// The same constants rounded to the precision `U`.
    pub fn cast<U: Real>(&self) -> Prepared<U> {
        let c = |v: &[f64]| v.iter().map(|&x| U::of(x)).collect::<Vec<U>>();
        Prepared {
            m: self.m.cast(),
            c: self.c.cast(),
            g: self.g.cast(),
            m_weights: c(&self.m_weights),
            c_weights: c(&self.c_weights),
            g_weights: c(&self.g_weights),
            friction: c(&self.friction),
            m_weights_t: c(&self.m_weights_t),
            m_sparse: self.m_sparse.as_ref().map(SparseM::cast),
        }
    }
}

/// Splits `buf` into consecutive pieces of the given lengths.
fn carve<T, const K: usize>(mut buf: &mut [T], lens: [usize; K]) -> [&mut [T]; K] {
    lens.map(|len| {
        let (head, tail) = std::mem::take(&mut buf).split_at_mut(len);
        buf = tail;
        head
    })
}

/// Arrays of a block.
const ARRAYS: usize = 19;

/// One block's arrays, `ld` rows per column (column-major, states fastest), carved from the
/// scratch in this order ([`Block::lens`]). Padding rows hold zeros on input and never reach
/// a real row.
struct Block<'s, T> {
    ld: usize,
    /// Real states.
    s: usize,
    /// `x_q` (`n` columns), `[x_q, x_v]` (`2n`), `qd` and `qdd` (`n` each).
    xq: &'s mut [T],
    xc: &'s mut [T],
    qd: &'s mut [T],
    qdd: &'s mut [T],
    /// The layers' weighted inputs (`2n + 1`).
    xw: &'s mut [T],
    /// G: activations (`nG + 1`) and, for the potential, slopes (`nG`).
    act_g: &'s mut [T],
    slope_g: &'s mut [T],
    /// M: activations (`nM + 1`), slopes (`nM`), their time derivatives (`nM + 1`) and
    /// `kappa` (`nM`).
    act_m: &'s mut [T],
    slope_m: &'s mut [T],
    adot: &'s mut [T],
    kappa: &'s mut [T],
    /// Triangles (`n(n+1)/2` each): `rho`, `M^`, `dM^/dt`.
    rho: &'s mut [T],
    up: &'s mut [T],
    updot: &'s mut [T],
    /// C: activations (`nC + 1`) and `C^` (`n^2`).
    act_c: &'s mut [T],
    cm: &'s mut [T],
    /// Working space of the gradient contractions (`2n + 2`).
    tmp: &'s mut [T],
    /// `-1/2 d(qd^T M^ qd)/dq` (`n`), and the torques (`n`).
    extra: &'s mut [T],
    out: &'s mut [T],
}

impl<'s, T: Real> Block<'s, T> {
    /// Columns per state of each array, in carving order.
    fn lens(p: &RbfParams) -> [usize; ARRAYS] {
        let n = p.dof;
        let t = tri_len(n);
        let (nm, nc, ng) = (
            p.m_layer.neurons(),
            p.c_layer.neurons(),
            p.g_layer.neurons(),
        );
        let christoffel = p.coriolis == Coriolis::Christoffel;
        let (nm_c, t_c) = if christoffel { (nm, t) } else { (0, 0) };
        [
            n,
            2 * n,
            n,
            n,
            2 * n + 1,
            ng + 1,
            match p.gravity {
                Gravity::Network => 0,
                Gravity::Potential => ng,
            },
            nm + 1,
            nm_c,
            nm_c + 1,
            nm_c,
            t_c,
            t,
            t_c,
            nc + 1,
            n * n,
            2 * n + 2,
            n,
            n,
        ]
    }

    /// Values of scratch a block of up to `states` states needs.
    fn scratch_len(p: &RbfParams, states: usize) -> usize {
        Self::lens(p).iter().sum::<usize>() * states.next_multiple_of(T::PAD)
    }

    fn carve(scratch: &'s mut [T], p: &RbfParams, s: usize) -> Self {
        let ld = s.next_multiple_of(T::PAD);
        let lens = Self::lens(p).map(|k| k * ld);
        let total: usize = lens.iter().sum();
        let [
            xq,
            xc,
            qd,
            qdd,
            xw,
            act_g,
            slope_g,
            act_m,
            slope_m,
            adot,
            kappa,
            rho,
            up,
            updot,
            act_c,
            cm,
            tmp,
            extra,
            out,
        ] = carve(&mut scratch[..total], lens);
        Self {
            ld,
            s,
            xq,
            xc,
            qd,
            qdd,
            xw,
            act_g,
            slope_g,
            act_m,
            slope_m,
            adot,
            kappa,
            rho,
            up,
            updot,
            act_c,
            cm,
            tmp,
            extra,
            out,
        }
    }

    /// Column `i` of `a`, real rows only.
    fn col(&self, a: &'s [T], i: usize) -> &'s [T] {
        &a[i * self.ld..i * self.ld + self.s]
    }
}

/// The steps of one block for one model in the precision `T` (the model's constants in it,
/// `prep`) on the kernels of `WIDE` and `FMA`.
struct Eval<'m, T, const WIDE: bool, const FMA: bool> {
    ctx: Ctx<WIDE, FMA>,
    model: &'m RbfModel,
    prep: &'m Prepared<T>,
}

impl<T: Real, const WIDE: bool, const FMA: bool> Eval<'_, T, WIDE, FMA> {
    /// The torques of the block: every step in order.
    #[inline(always)]
    fn torques(&self, b: &mut Block<'_, T>) {
        self.gravity(b);
        self.mass(b);
        self.motion(b);
    }

    /// Steps 4 to 6, the ones that read the velocities and accelerations (steps 2 and 3 read
    /// the positions alone).
    #[inline(always)]
    fn motion(&self, b: &mut Block<'_, T>) {
        if self.model.p.coriolis == Coriolis::Christoffel {
            self.christoffel(b);
        }
        self.inertia(b);
        self.velocity(b);
    }

    /// Step 1: Normalised inputs, velocities and accelerations of states `s0 .. s0 + b.s`.
    #[inline(always)]
    fn load(&self, b: &mut Block<'_, T>, states: &StateBatch<'_>, s0: usize) {
        let p = &self.model.p;
        let (n, ld, s) = (p.dof, b.ld, b.s);
        let norm = &p.normalisation;
        for i in 0..n {
            let (c, h, sc) = (norm.q_centre[i], norm.q_half_range[i], norm.qd_scale[i]);
            let [q, qd, qdd] = states.joint(i, s0, s);
            for (k, (&qv, &qdv)) in q.iter().zip(qd).enumerate() {
                let x = T::of((qv - c) / h);
                b.xq[i * ld + k] = x;
                b.xc[i * ld + k] = x;
                b.xc[(n + i) * ld + k] = T::of(qdv / sc);
            }
            convert(&mut b.qd[i * ld..i * ld + s], qd);
            convert(&mut b.qdd[i * ld..i * ld + s], qdd);
            for a in [&mut *b.xq, &mut *b.qd, &mut *b.qdd] {
                a[i * ld + s..(i + 1) * ld].fill(T::ZERO);
            }
            b.xc[i * ld + s..(i + 1) * ld].fill(T::ZERO);
            b.xc[(n + i) * ld + s..(n + i + 1) * ld].fill(T::ZERO);
        }
    }

    /// Step 2: `G^` straight into the output (which it initialises).
    #[inline(always)]
    fn gravity(&self, b: &mut Block<'_, T>) {
        let (p, ctx, prep) = (&self.model.p, self.ctx, self.prep);
        let (n, ld) = (p.dof, b.ld);
        let layer = &prep.g;
        match p.gravity {
            Gravity::Network => {
                layer.activations(ctx, b.xq, b.act_g, b.xw, None);
                ctx.gemm(b.out, b.act_g, &prep.g_weights, layer.neurons + 1, n);
            }
            Gravity::Potential => {
                // G_d = g0_d + sum_j w_j grad_jd.
                layer.activations(ctx, b.xq, b.act_g, b.xw, Some(&mut *b.slope_g));
                for (j, &w) in prep.g_weights[n..].iter().enumerate() {
                    b.slope_g[j * ld..(j + 1) * ld]
                        .iter_mut()
                        .for_each(|g| *g *= w);
                }
                let to = Affine {
                    scale: T::ONE,
                    offset: &prep.g_weights[..n],
                };
                layer.contract_gradients(ctx, b.xq, b.slope_g, to, b.out, b.tmp);
            }
        }
    }

    /// Step 3: The M layer's activations (and, for the Christoffel form, slopes) and the triangle
    /// of `M^` into `up`.
    #[inline(always)]
    fn mass(&self, b: &mut Block<'_, T>) {
        let (p, ctx) = (&self.model.p, self.ctx);
        let (t, nm) = (tri_len(p.dof), p.m_layer.neurons());
        let slope = match p.coriolis {
            Coriolis::Christoffel => Some(&mut *b.slope_m),
            Coriolis::Network => None,
        };
        self.prep.m.activations(ctx, b.xq, b.act_m, b.xw, slope);
        match &self.prep.m_sparse {
            Some(sp) => sp.apply(ctx, b.up, b.act_m, nm, true),
            None => ctx.gemm(b.up, b.act_m, &self.prep.m_weights, nm + 1, t),
        }
    }

    /// Step 4: The Christoffel form's torques, `dM^/dt qd - 1/2 d(qd^T M^ qd)/dq`, added to the
    /// output.
    #[inline(always)]
    fn christoffel(&self, b: &mut Block<'_, T>) {
        let (p, ctx, prep) = (&self.model.p, self.ctx, self.prep);
        let (n, ld, s) = (p.dof, b.ld, b.s);
        let (t, nm) = (tri_len(n), p.m_layer.neurons());
        // rho_p = (1 or 2) qd_a qd_b over the upper triangle.
        let mut at = 0;
        for a in 0..n {
            for c in a..n {
                let f = if a == c { T::ONE } else { T::of(2.0) };
                let (x, y) = (&b.qd[a * ld..(a + 1) * ld], &b.qd[c * ld..(c + 1) * ld]);
                for ((r, &x), &y) in b.rho[at * ld..(at + 1) * ld].iter_mut().zip(x).zip(y) {
                    *r = f * x * y;
                }
                at += 1;
            }
        }
        // kappa_j = sum_p W_(1 + j) p rho_p, then g_j = f_j kappa_j in place, and
        // extra_d = -1/2 sum_j kappa_j grad_jd.
        match &prep.m_sparse {
            Some(sp) => sp.kappa(ctx, b.kappa, b.rho),
            None => ctx.gemm(b.kappa, b.rho, &prep.m_weights_t, t, nm),
        }
        for (g, &f) in b.kappa[..nm * ld].iter_mut().zip(&b.slope_m[..nm * ld]) {
            *g *= f;
        }
        let to = Affine {
            scale: T::of(-0.5),
            offset: &[T::ZERO; MAX_DOF],
        };
        prep.m
            .contract_gradients(ctx, b.xq, b.kappa, to, b.extra, b.tmp);
        // dM^/dt = Adot W.
        prep.m
            .time_derivatives(ctx, b.xq, b.qd, b.slope_m, b.adot, b.tmp);
        match &prep.m_sparse {
            Some(sp) => sp.apply(ctx, b.updot, b.adot, nm, false),
            None => ctx.gemm(b.updot, b.adot, &prep.m_weights, nm + 1, t),
        }
        for i in 0..n {
            let o = &mut b.out[i * ld..i * ld + s];
            for k in 0..n {
                let pk = self.model.tri[i * n + k];
                let ud = &b.updot[pk * ld..pk * ld + s];
                for ((o, &u), &v) in o.iter_mut().zip(ud).zip(&b.qd[k * ld..k * ld + s]) {
                    *o += u * v;
                }
            }
            for (o, &e) in o.iter_mut().zip(&b.extra[i * ld..i * ld + s]) {
                *o += e;
            }
        }
    }

    /// Step 5: `M^ qdd`, added to the output.
    #[inline(always)]
    fn inertia(&self, b: &mut Block<'_, T>) {
        let n = self.model.p.dof;
        let (ld, s) = (b.ld, b.s);
        for i in 0..n {
            let o = &mut b.out[i * ld..i * ld + s];
            for k in 0..n {
                let u = &b.up[self.model.tri[i * n + k] * ld..][..s];
                for ((o, &u), &a) in o.iter_mut().zip(u).zip(&b.qdd[k * ld..k * ld + s]) {
                    *o += u * a;
                }
            }
        }
    }

    /// Step 6: `C^ qd` (the network; a residual in the Christoffel form) and the friction
    /// extension, added to the output.
    #[inline(always)]
    fn velocity(&self, b: &mut Block<'_, T>) {
        let (p, ctx, prep) = (&self.model.p, self.ctx, self.prep);
        let (n, ld, s) = (p.dof, b.ld, b.s);
        let nc = p.c_layer.neurons() + 1;
        prep.c.activations(ctx, b.xc, b.act_c, b.xw, None);
        ctx.gemm(b.cm, b.act_c, &prep.c_weights, nc, n * n);
        for i in 0..n {
            let o = &mut b.out[i * ld..i * ld + s];
            for k in 0..n {
                let c = &b.cm[(i * n + k) * ld..(i * n + k) * ld + s];
                for ((o, &c), &v) in o.iter_mut().zip(c).zip(&b.qd[k * ld..k * ld + s]) {
                    *o += c * v;
                }
            }
            if !prep.friction.is_empty() {
                for k in 0..n {
                    let fk = prep.friction[i * n + k];
                    for (o, &v) in o.iter_mut().zip(&b.qd[k * ld..k * ld + s]) {
                        *o += fk * T::of(sign(v.f64()));
                    }
                }
            }
        }
    }
}

/// `dst = src` rounded to the precision `T`.
#[inline(always)]
fn convert<T: Real>(dst: &mut [T], src: &[f64]) {
    for (d, &v) in dst.iter_mut().zip(src) {
        *d = T::of(v);
    }
}
