//! Batches through the block steps of [`super`]: blocks of up to [`CHUNK`] states, a batch of
//! one block split between two threads, the velocity rows' shared positions, the scalar
//! entry points' scratch, and the model's prediction entry points in either precision.

use std::cell::RefCell;
use std::thread::LocalKey;

use super::super::gemm::{Isa, Kernels, PAD, Real, Vectorised, dispatch};
use super::super::model::{Accuracy, MAX_DOF, RbfModel, tri_len};
use super::{Block, CHUNK, Ctx, Eval, Prepared, convert};
use crate::dynamics::{StateBatch, VelocityRows};

thread_local! {
    /// Working memory of the scalar entry points (one state, one block).
    static SCRATCH: RefCell<Vec<f64>> = const { RefCell::new(Vec::new()) };
    /// Working memory of the single-precision evaluation (its blocks are `f32`).
    static SCRATCH_F32: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` with this thread's scratch buffer (a fresh one if it is in use or gone), so that
/// repeated single-state calls do not allocate.
pub(in crate::identify::rbf) fn with_scratch<R>(f: impl FnOnce(&mut Vec<f64>) -> R) -> R {
    with_local(&SCRATCH, f)
}

/// [`with_scratch`] for the thread-local buffer `key`.
fn with_local<T: 'static, R>(
    key: &'static LocalKey<RefCell<Vec<T>>>,
    f: impl FnOnce(&mut Vec<T>) -> R,
) -> R {
    let mut buf = key
        .try_with(|c| c.try_borrow_mut().map(|mut v| std::mem::take(&mut *v)).ok())
        .ok()
        .flatten()
        .unwrap_or_default();
    let out = f(&mut buf);
    let _ = key.try_with(|c| {
        if let Ok(mut v) = c.try_borrow_mut() {
            *v = buf;
        }
    });
    out
}

/// `dst = src` as doubles.
#[inline(always)]
fn widen<T: Real>(dst: &mut [f64], src: &[T]) {
    for (d, &v) in dst.iter_mut().zip(src) {
        *d = v.f64();
    }
}

/// The torques of a batch's states `span.0 .. span.1`, block by block (see
/// [`RbfModel::predict`]).
struct Torques<'a, T> {
    model: &'a RbfModel,
    prep: &'a Prepared<T>,
    states: &'a StateBatch<'a>,
    span: (usize, usize),
    tau: &'a mut [f64],
    scratch: &'a mut Vec<T>,
}

impl<T: Real> Vectorised for Torques<'_, T> {
    type Output = ();

    #[inline(always)]
    fn run<const WIDE: bool, const FMA: bool>(self, isa: Isa<WIDE, FMA>) {
        let (p, len) = (&self.model.p, self.states.len());
        let (mut s0, end) = self.span;
        let need = Block::<T>::scratch_len(p, CHUNK.min(end - s0));
        if self.scratch.len() < need {
            self.scratch.resize(need, T::ZERO);
        }
        while s0 < end {
            let s = CHUNK.min(end - s0);
            let tau = &mut *self.tau;
            block(
                isa,
                (self.model, self.prep),
                self.states,
                (s0, s),
                self.scratch,
                |i, col| widen(&mut tau[i * len + s0..i * len + s0 + s], col),
            );
            s0 += s;
        }
    }
}

/// The torques of states `s0 .. s0 + s` (at most one block), joint `i`'s handed to
/// `write(i, column)`.
#[inline(always)]
fn block<T: Real, const WIDE: bool, const FMA: bool>(
    isa: Isa<WIDE, FMA>,
    (model, prep): (&RbfModel, &Prepared<T>),
    states: &StateBatch<'_>,
    (s0, s): (usize, usize),
    scratch: &mut [T],
    mut write: impl FnMut(usize, &[T]),
) {
    let mut b = Block::carve(scratch, &model.p, s);
    let eval = Eval {
        ctx: Ctx { isa, ld: b.ld },
        model,
        prep,
    };
    eval.load(&mut b, states, s0);
    eval.torques(&mut b);
    for i in 0..model.p.dof {
        write(i, b.col(b.out, i));
    }
}

/// The torques of a batch with [`VelocityRows`], block by block (see
/// [`RbfModel::predict_velocity_rows`]).
struct RowsTorques<'a, T> {
    model: &'a RbfModel,
    prep: &'a Prepared<T>,
    states: &'a StateBatch<'a>,
    rows: VelocityRows,
    tau: &'a mut [f64],
    scratch: &'a mut Vec<T>,
}

impl<T: Real> Vectorised for RowsTorques<'_, T> {
    type Output = ();

    #[inline(always)]
    fn run<const WIDE: bool, const FMA: bool>(mut self, isa: Isa<WIDE, FMA>) {
        let (p, rows) = (&self.model.p, self.rows);
        let g = rows.group;
        // Row 0's states per block of positions: the block of every row's copies of them is
        // at most a block.
        let per = (CHUNK / (1 + rows.end - rows.start)).clamp(1, g);
        let need = Block::<T>::scratch_len(p, per)
            + Block::<T>::scratch_len(p, per * (1 + rows.end - rows.start));
        if self.scratch.len() < need {
            self.scratch.resize(need, T::ZERO);
        }
        // Row 0 and the rows that repeat it, `per` of row 0's states at a time.
        let mut m0 = 0;
        while m0 < g {
            let s = per.min(g - m0);
            self.repeated_block(isa, (m0, s));
            m0 += s;
        }
    }
}

impl<T: Real> RowsTorques<'_, T> {
    /// States `m0 .. m0 + s` of row 0 and the same states of every row that repeats it:
    /// steps 1 to 3 on row 0's `s` states, their results copied into a block that holds the
    /// `s` states of every row one row after another (`x_q`, the positions' half of `[x_q,
    /// x_v]`, the M layer's slopes, `M^` and `G^`: all that steps 4 to 6 read of the
    /// positions), then steps 4 to 6 on that block. Every state's arithmetic is the plain
    /// batch's.
    #[inline(always)]
    fn repeated_block<const WIDE: bool, const FMA: bool>(
        &mut self,
        isa: Isa<WIDE, FMA>,
        (m0, s): (usize, usize),
    ) {
        let (model, prep, states, rows) = (self.model, self.prep, self.states, self.rows);
        let p = &model.p;
        let (n, len, copies) = (p.dof, states.len(), 1 + rows.end - rows.start);
        let (a, rest) = self.scratch.split_at_mut(Block::<T>::scratch_len(p, s));
        let mut pos = Block::carve(a, p, s);
        let mut all = Block::carve(rest, p, s * copies);
        let eval = |ld| Eval {
            ctx: Ctx { isa, ld },
            model,
            prep,
        };
        let first = eval(pos.ld);
        first.load(&mut pos, states, m0);
        first.gravity(&mut pos);
        first.mass(&mut pos);
        let row = |c: usize| if c == 0 { 0 } else { rows.start + c - 1 };
        let (ldp, lda) = (pos.ld, all.ld);
        let columns = |from: &[T], to: &mut [T], k: usize| {
            for j in 0..k {
                let src = &from[j * ldp..j * ldp + s];
                let dst = &mut to[j * lda..(j + 1) * lda];
                for c in 0..copies {
                    dst[c * s..(c + 1) * s].copy_from_slice(src);
                }
                dst[copies * s..].fill(T::ZERO);
            }
        };
        let (nm_c, t) = (pos.slope_m.len() / ldp, tri_len(n));
        columns(pos.xq, all.xq, n);
        columns(pos.xc, all.xc, n);
        columns(pos.slope_m, all.slope_m, nm_c);
        columns(pos.up, all.up, t);
        columns(pos.out, all.out, n);
        for i in 0..n {
            let sc = p.normalisation.qd_scale[i];
            for c in 0..copies {
                let [_, qd, qdd] = states.joint(i, row(c) * rows.group + m0, s);
                let at = i * lda + c * s;
                for (k, &v) in qd.iter().enumerate() {
                    all.xc[(n + i) * lda + c * s + k] = T::of(v / sc);
                }
                convert(&mut all.qd[at..at + s], qd);
                convert(&mut all.qdd[at..at + s], qdd);
            }
            let pad = i * lda + copies * s..(i + 1) * lda;
            all.qd[pad.clone()].fill(T::ZERO);
            all.qdd[pad].fill(T::ZERO);
            all.xc[(n + i) * lda + copies * s..(n + i + 1) * lda].fill(T::ZERO);
        }
        eval(lda).motion(&mut all);
        for c in 0..copies {
            let s0 = row(c) * rows.group + m0;
            for i in 0..n {
                let from = &all.out[i * lda + c * s..i * lda + (c + 1) * s];
                widen(&mut self.tau[i * len + s0..i * len + s0 + s], from);
            }
        }
    }
}

/// One part of a batch split in two ([`RbfModel::predict_in`]): states `s0 .. s0 + s`, joint
/// `i`'s torques into `tau[i]`.
struct Part<'a, 't, T> {
    model: &'a RbfModel,
    prep: &'a Prepared<T>,
    states: &'a StateBatch<'a>,
    part: (usize, usize),
    tau: &'a mut [&'t mut [f64]],
    scratch: &'a mut [T],
}

impl<T: Real> Vectorised for Part<'_, '_, T> {
    type Output = ();

    #[inline(always)]
    fn run<const WIDE: bool, const FMA: bool>(self, isa: Isa<WIDE, FMA>) {
        let tau = self.tau;
        block(
            isa,
            (self.model, self.prep),
            self.states,
            self.part,
            self.scratch,
            |i, col| widen(tau[i], col),
        );
    }
}

/// States per part below which a batch is not split between threads: a part of 16 states
/// takes about 20 us with the shipped model, several times the cost of handing it over.
const SPLIT_MIN: usize = 16;

/// Where a batch of `len` states is split in two for two threads, if it is: a batch of one
/// block that would otherwise run on one core (a line search's single candidate, 36 states),
/// at a multiple of [`PAD`] so that the parts' padded rows are the whole's in double
/// precision.
pub(in crate::identify::rbf) fn split_point(len: usize) -> Option<usize> {
    let first = len / 2 / PAD * PAD;
    (len <= CHUNK && first >= SPLIT_MIN && rayon::current_num_threads() > 1).then_some(first)
}

/// Steps 1 and 3 on one state: the triangle of `M^`.
struct MassTriangle<'a, T> {
    model: &'a RbfModel,
    prep: &'a Prepared<T>,
    q: &'a [f64],
    up: &'a mut [f64],
    scratch: &'a mut Vec<T>,
}

impl<T: Real> Vectorised for MassTriangle<'_, T> {
    type Output = ();

    #[inline(always)]
    fn run<const WIDE: bool, const FMA: bool>(self, isa: Isa<WIDE, FMA>) {
        let p = &self.model.p;
        let n = p.dof;
        let need = Block::<T>::scratch_len(p, 1);
        if self.scratch.len() < need {
            self.scratch.resize(need, T::ZERO);
        }
        let zero = [0.0; MAX_DOF];
        let states = StateBatch::new(n, 1, self.q, &zero[..n], &zero[..n]);
        let mut b = Block::carve(self.scratch, p, 1);
        let eval = Eval {
            ctx: Ctx { isa, ld: b.ld },
            model: self.model,
            prep: self.prep,
        };
        eval.load(&mut b, &states, 0);
        eval.mass(&mut b);
        for (k, u) in self.up[..tri_len(n)].iter_mut().enumerate() {
            *u = b.up[k * b.ld].f64();
        }
    }
}

impl RbfModel {
    /// Torques of `states` into `tau` (joint-major like the states) on `kernels`, with the
    /// model's own [`Accuracy`].
    ///
    /// # Panics
    ///
    /// If the states are not of the model's joints or `tau` is shorter than theirs.
    pub(in crate::identify::rbf) fn predict(
        &self,
        states: &StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
        kernels: Kernels,
    ) {
        self.predict_with(states, tau, scratch, kernels, self.accuracy);
    }

    /// [`predict`](Self::predict) at `accuracy`: in double precision on `scratch`, in single
    /// precision on this thread's own scratch.
    pub(in crate::identify::rbf) fn predict_with(
        &self,
        states: &StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
        kernels: Kernels,
        accuracy: Accuracy,
    ) {
        match accuracy {
            Accuracy::Full => self.predict_in(&self.prep, states, tau, scratch, kernels),
            Accuracy::Single => with_local(&SCRATCH_F32, |scratch| {
                self.predict_in(&self.single, states, tau, scratch, kernels)
            }),
        }
    }

    /// [`predict`](Self::predict) in the precision of `prep`.
    fn predict_in<T: Real>(
        &self,
        prep: &Prepared<T>,
        states: &StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<T>,
        kernels: Kernels,
    ) {
        let n = self.p.dof;
        states.check(n, tau);
        let len = states.len();
        if let Some(first) = split_point(len) {
            // Two parts on two threads, each into its own rows of `tau` and its own scratch.
            let (na, nb) = (
                Block::<T>::scratch_len(&self.p, first),
                Block::<T>::scratch_len(&self.p, len - first),
            );
            if scratch.len() < na + nb {
                scratch.resize(na + nb, T::ZERO);
            }
            let (sa, sb) = scratch.split_at_mut(na);
            let mut a: [&mut [f64]; MAX_DOF] = Default::default();
            let mut b: [&mut [f64]; MAX_DOF] = Default::default();
            for ((row, a), b) in tau[..n * len].chunks_exact_mut(len).zip(&mut a).zip(&mut b) {
                (*a, *b) = row.split_at_mut(first);
            }
            let part = |part, tau, scratch| Part {
                model: self,
                prep,
                states,
                part,
                tau,
                scratch,
            };
            rayon::join(
                || dispatch(part((0, first), &mut a[..n], sa), kernels),
                || {
                    dispatch(
                        part((first, len - first), &mut b[..n], &mut sb[..nb]),
                        kernels,
                    )
                },
            );
            return;
        }
        let job = Torques {
            model: self,
            prep,
            states,
            span: (0, len),
            tau,
            scratch,
        };
        dispatch(job, kernels);
    }

    /// [`predict`](Self::predict) of a batch whose `rows` repeat the positions and
    /// accelerations of its first row ([`VelocityRows`]): the G and M networks (steps 2 and 3,
    /// functions of `q` alone) are evaluated once for those rows. The torques are the plain
    /// batch's, bit for bit: every state's arithmetic is the same.
    ///
    /// # Panics
    ///
    /// As `predict`, and if `rows` do not [fit](VelocityRows::fits) the batch.
    pub(in crate::identify::rbf) fn predict_velocity_rows(
        &self,
        states: &StateBatch<'_>,
        rows: VelocityRows,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
        kernels: Kernels,
    ) {
        states.check(self.p.dof, tau);
        assert!(
            rows.fits(states.len()),
            "velocity rows {rows:?} do not fit a batch of {} states",
            states.len()
        );
        rows.debug_check(states);
        match self.accuracy {
            Accuracy::Full => {
                self.velocity_rows_in(&self.prep, states, rows, tau, scratch, kernels)
            }
            Accuracy::Single => with_local(&SCRATCH_F32, |scratch| {
                self.velocity_rows_in(&self.single, states, rows, tau, scratch, kernels)
            }),
        }
    }

    /// [`predict_velocity_rows`](Self::predict_velocity_rows) in the precision of `prep`.
    fn velocity_rows_in<T: Real>(
        &self,
        prep: &Prepared<T>,
        states: &StateBatch<'_>,
        rows: VelocityRows,
        tau: &mut [f64],
        scratch: &mut Vec<T>,
        kernels: Kernels,
    ) {
        // The states of no repeating row as a plain batch, each span its own job (one job
        // for all would be too large for the compiler to inline the steps into).
        let g = rows.group;
        for span in [(g, rows.start * g), (rows.end * g, states.len())] {
            if span.0 < span.1 {
                let job = Torques {
                    model: self,
                    prep,
                    states,
                    span,
                    tau: &mut *tau,
                    scratch: &mut *scratch,
                };
                dispatch(job, kernels);
            }
        }
        let job = RowsTorques {
            model: self,
            prep,
            states,
            rows,
            tau,
            scratch,
        };
        dispatch(job, kernels);
    }

    /// The upper triangle of `M^(q)` into `up` (`p(i, k)` order), at the model's accuracy.
    pub(in crate::identify::rbf) fn mass_triangle(
        &self,
        q: &[f64],
        up: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        match self.accuracy {
            Accuracy::Full => dispatch(
                MassTriangle {
                    model: self,
                    prep: &self.prep,
                    q,
                    up,
                    scratch,
                },
                Kernels::Best,
            ),
            Accuracy::Single => with_local(&SCRATCH_F32, |scratch| {
                dispatch(
                    MassTriangle {
                        model: self,
                        prep: &self.single,
                        q,
                        up,
                        scratch,
                    },
                    Kernels::Best,
                )
            }),
        }
    }
}
