//! The frame-based dense reference: the same hardware network computed layer by layer per
//! time step with im2col and matrix products on faer.
//!
//! Integer-exact: the quantised values are integers held in `f64`, whose sums stay far below
//! 2^53, so any summation order gives the same result. Tests compare the event engine's
//! potentials and spike counts with this executor exactly. DynapCNN layers follow sinabs's
//! multi-spike rule here (the chip's per-event rule depends on event order and has no
//! frame-based form): a layer's bias is added at every step, or, for a leaking layer
//! ([`Leak`]), once per slow-clock tick that falls into the step.
//!
//! This module knows nothing of timing.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};

use crate::io::Frame;
use crate::neuron::{dynapcnn, loihi, Arith, HwLayer, HwNet, HwNeuron, Synapses};

pub use crate::io::{LayerTrace, StepTrace};

/// An input frame does not fit the network. Fatal for the run.
#[derive(Debug, thiserror::Error)]
#[error("frame is {frame}, the network reads {net}")]
pub struct DenseError {
    /// Frame shape.
    pub frame: crate::model::Shape,
    /// Network input shape.
    pub net: crate::model::Shape,
}

/// The weight matrix `[K, F]` of a layer, rows in im2col (or linear column) order.
fn weight_matrix(l: &HwLayer) -> Mat<f64> {
    let f = l.out_shape.c;
    match l.synapses {
        Synapses::Conv {
            kernel: [kh, kw],
            flip,
            ..
        } => {
            let c = l.in_shape.c;
            Mat::from_fn(c * kh * kw, f, |r, o| {
                let (ci, ky, kx) = (r / (kh * kw), (r / kw) % kh, r % kw);
                let (sy, sx) = if flip {
                    (kh - 1 - ky, kw - 1 - kx)
                } else {
                    (ky, kx)
                };
                l.conv_weight(o, ci, sy, sx) as f64
            })
        }
        Synapses::Linear { .. } => {
            let n = l.in_shape.len();
            Mat::from_fn(n, f, |j, o| l.weight[o * n + j] as f64)
        }
    }
}

/// Synaptic input of every neuron (C order `f * P + p`) for input map `x` (C order).
fn currents(l: &HwLayer, b: &Mat<f64>, x: &[i64]) -> Vec<i64> {
    let f = l.out_shape.c;
    let np = l.out_shape.h * l.out_shape.w;
    let a = match l.synapses {
        Synapses::Conv {
            kernel: [kh, kw],
            stride: [sh, sw],
            pad: [ph, pw],
            ..
        } => {
            let (h, w) = (l.in_shape.h, l.in_shape.w);
            let ow = l.out_shape.w;
            Mat::from_fn(np, l.in_shape.c * kh * kw, |p, r| {
                let (ci, ky, kx) = (r / (kh * kw), (r / kw) % kh, r % kw);
                let (oy, ox) = (p / ow, p % ow);
                let y = (oy * sh + ky).checked_sub(ph).filter(|&y| y < h);
                let xx = (ox * sw + kx).checked_sub(pw).filter(|&x| x < w);
                match (y, xx) {
                    (Some(y), Some(xx)) => x[(ci * h + y) * w + xx] as f64,
                    _ => 0.0,
                }
            })
        }
        Synapses::Linear { .. } => {
            let mut row = vec![0.0; x.len()];
            for (i, &v) in x.iter().enumerate() {
                row[l.column_of(i)] = v as f64;
            }
            Mat::from_fn(1, x.len(), |_, j| row[j])
        }
    };
    let mut d = Mat::<f64>::zeros(np, f);
    matmul(
        d.as_mut(),
        Accum::Replace,
        a.as_ref(),
        b.as_ref(),
        1.0,
        Par::Seq,
    );
    let mut out = vec![0i64; f * np];
    for o in 0..f {
        for p in 0..np {
            out[o * np + p] = d[(p, o)] as i64;
        }
    }
    out
}

/// The slow-clock leak of DynapCNN layers under the sinabs rule: which hardware layers
/// leak (their bias is added once per tick instead of once per step) and how many ticks fall
/// into each step (see [`crate::neuron::dynapcnn::slow_clock_ticks`]).
#[derive(Debug, Clone, Copy)]
pub struct Leak<'a> {
    /// Per hardware layer: whether its bias leaks.
    pub layers: &'a [bool],
    /// Ticks per step (missing steps: none).
    pub ticks: &'a [u64],
}

/// Runs `frame` for `steps` steps; returns every hardware layer's trace.
pub fn run(hw: &HwNet, frame: &Frame, steps: usize) -> Result<Vec<LayerTrace>, DenseError> {
    Ok(simulate(hw, &vec![frame; steps], false, None)?.0)
}

/// [`run`] with the leaking layers of `leak` taking their bias on slow-clock ticks.
pub fn run_leak(
    hw: &HwNet,
    frame: &Frame,
    steps: usize,
    leak: Leak<'_>,
) -> Result<Vec<LayerTrace>, DenseError> {
    Ok(simulate(hw, &vec![frame; steps], false, Some(leak))?.0)
}

/// Runs `frames[t]` at step `t` with the leaking layers of `leak` taking their bias on
/// slow-clock ticks (`leak.ticks[t]` in step `t`: per-step input, each step its own window).
pub fn run_steps_leak(
    hw: &HwNet,
    frames: &[Frame],
    leak: Leak<'_>,
) -> Result<Vec<LayerTrace>, DenseError> {
    Ok(simulate(hw, &frames.iter().collect::<Vec<_>>(), false, Some(leak))?.0)
}

/// Runs `frames[t]` at step `t`; returns every hardware layer's trace over the run and its
/// state after every step (`synops` left empty: the dense reference does not count them).
pub fn run_steps(
    hw: &HwNet,
    frames: &[Frame],
) -> Result<(Vec<LayerTrace>, Vec<StepTrace>), DenseError> {
    simulate(hw, &frames.iter().collect::<Vec<_>>(), true, None)
}

fn simulate(
    hw: &HwNet,
    frames: &[&Frame],
    record: bool,
    leak: Option<Leak<'_>>,
) -> Result<(Vec<LayerTrace>, Vec<StepTrace>), DenseError> {
    if let Some(frame) = frames.iter().find(|f| f.shape != hw.input) {
        return Err(DenseError {
            frame: frame.shape,
            net: hw.input,
        });
    }
    let values = |frame: &Frame| -> Vec<i64> {
        let pooled = hw.dvs_pool.map(|p| p.apply(hw.input, &frame.data));
        pooled
            .as_deref()
            .unwrap_or(&frame.data)
            .iter()
            .map(|&v| match hw.arith {
                Arith::Dynapcnn => v.min(crate::io::MAX_INPUT_COUNT) as i64,
                Arith::Loihi => i64::from(v != 0),
                Arith::Akida => v.min(hw.input_max) as i64,
            })
            .collect()
    };
    let mut steps: Vec<StepTrace> = if record {
        hw.layers
            .iter()
            .map(|l| StepTrace::new(l.neurons(), l.post_shape.len()))
            .collect()
    } else {
        Vec::new()
    };
    let mats: Vec<Mat<f64>> = hw.layers.iter().map(weight_matrix).collect();
    let mut traces: Vec<LayerTrace> = hw
        .layers
        .iter()
        .map(|l| {
            let n = l.neurons();
            LayerTrace {
                spikes: if hw.arith == Arith::Akida {
                    Vec::new()
                } else {
                    vec![0; n]
                },
                state: vec![0; n],
                current: if hw.arith == Arith::Loihi {
                    vec![0; n]
                } else {
                    Vec::new()
                },
                output: vec![0; l.post_shape.len()],
            }
        })
        .collect();
    let mut delay: Vec<Vec<i64>> = hw.layers.iter().map(|l| vec![0; l.neurons()]).collect();
    for (step, frame) in frames.iter().enumerate() {
        let input = values(frame);
        let mut posts: Vec<Vec<i64>> = Vec::with_capacity(hw.layers.len());
        for (li, l) in hw.layers.iter().enumerate() {
            let spikes_before = if record {
                traces[li].spikes.clone()
            } else {
                Vec::new()
            };
            let x: Vec<i64> = if l.inputs.is_empty() {
                input.clone()
            } else {
                let mut s = vec![0i64; l.in_shape.len()];
                for &j in &l.inputs {
                    for (a, b) in s.iter_mut().zip(&posts[j]) {
                        *a += b;
                    }
                }
                s
            };
            let cur = currents(l, &mats[li], &x);
            let np = l.out_shape.h * l.out_shape.w;
            let tr = &mut traces[li];
            let (ph, pw) = (l.post_shape.h, l.post_shape.w);
            let ow = l.out_shape.w;
            let mut post = vec![0i64; l.post_shape.len()];
            match l.neuron {
                HwNeuron::If(p) => {
                    // A leaking layer's bias comes with the step's ticks, not the step.
                    let leak_ticks = leak
                        .filter(|lk| lk.layers.get(li).copied().unwrap_or(false))
                        .map(|lk| lk.ticks.get(step).copied().unwrap_or(0));
                    for (i, &c) in cur.iter().enumerate() {
                        let o = i / np;
                        let b = match leak_ticks {
                            Some(k) => dynapcnn::leak_input(l.bias[o], k),
                            None => l.bias[o],
                        };
                        let mut v = tr.state[i] as i32;
                        let n = dynapcnn::step(&mut v, (c as i32).saturating_add(b), &p);
                        tr.state[i] = v as i64;
                        tr.spikes[i] += n as u64;
                        if n > 0 {
                            let pos = i % np;
                            match &l.pool {
                                None => post[i] += n as i64,
                                Some(pl) => {
                                    for py in pl.windows(0, pos / ow, ph) {
                                        for px in pl.windows(1, pos % ow, pw) {
                                            post[(o * ph + py) * pw + px] += n as i64;
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
                HwNeuron::Lif(p) => {
                    for (i, &c) in cur.iter().enumerate() {
                        let a = std::mem::replace(&mut delay[li][i], c);
                        let (mut u, mut v) = (tr.current[i] as i32, tr.state[i] as i32);
                        let p = match l.lif_bias.get(i) {
                            Some(&bias) => loihi::LifParams { bias, ..p },
                            None => p,
                        };
                        let fired = loihi::lif_step(
                            &mut u,
                            &mut v,
                            loihi::weight_exp_shift(a, p.weight_exp),
                            &p,
                        );
                        tr.current[i] = u as i64;
                        tr.state[i] = v as i64;
                        if fired {
                            tr.spikes[i] += 1;
                            post[i] = 1;
                        }
                    }
                }
                HwNeuron::Akida(_) | HwNeuron::None => {
                    for (i, &c) in cur.iter().enumerate() {
                        tr.state[i] = c + l.bias[i / np] as i64;
                    }
                    for (q, out) in post.iter_mut().enumerate() {
                        let (o, py, px) = (q / (ph * pw), (q / pw) % ph, q % pw);
                        let v = match &l.pool {
                            None => tr.state[o * np + py * ow + px],
                            Some(pl) if !pl.max => {
                                // Global average pooling: the sum of the window's potentials.
                                let mut sum = 0i64;
                                for y in 0..l.out_shape.h {
                                    for x in 0..ow {
                                        sum += tr.state[o * np + y * ow + x];
                                    }
                                }
                                sum
                            }
                            Some(pl) => {
                                let mut best = i64::MIN;
                                for dy in 0..pl.kernel[0] {
                                    for dx in 0..pl.kernel[1] {
                                        let y = (py * pl.stride[0] + dy)
                                            .checked_sub(pl.pad[0])
                                            .filter(|&y| y < l.out_shape.h);
                                        let x = (px * pl.stride[1] + dx)
                                            .checked_sub(pl.pad[1])
                                            .filter(|&x| x < ow);
                                        if let (Some(y), Some(x)) = (y, x) {
                                            best = best.max(tr.state[o * np + y * ow + x]);
                                        }
                                    }
                                }
                                best
                            }
                        };
                        *out = l.activate(o, v);
                    }
                }
            }
            for (a, b) in tr.output.iter_mut().zip(&post) {
                *a += b;
            }
            if let Some(st) = steps.get_mut(li) {
                st.steps += 1;
                st.spikes.extend(
                    tr.spikes
                        .iter()
                        .zip(&spikes_before)
                        .map(|(a, b)| (a - b) as u32),
                );
                st.v.extend_from_slice(&tr.state);
                st.u.extend_from_slice(&tr.current);
                st.events_out.extend_from_slice(&post);
            }
            posts.push(post);
        }
    }
    Ok((traces, steps))
}
