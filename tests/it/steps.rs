//! Time-varying input and per-step traces: hand-written reference integrators for each chip
//! family, the engine's trace against the dense reference at every step, and tracing that
//! changes nothing else.

use neurochip::chip::{self, ChipSpec};
use neurochip::dense;
use neurochip::engine::{DynapRule, Engine, Frame, Layout, RunOptions, StepTrace, Stimulus};
use neurochip::model::{Network, Shape};
use neurochip::neuron::HwNeuron;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::nets::*;

fn engine(chip: &ChipSpec, net: &Network, opts: &RunOptions) -> Engine {
    let layout = Layout::sequential(chip, net).unwrap();
    Engine::new(chip, net, &layout, opts).unwrap()
}

/// `n` frames of `shape` whose elements are set with probability `density` (values 1..=max).
fn frames(seed: u64, shape: Shape, n: usize, density: f64, max: u32) -> Vec<Frame> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let data = (0..shape.len())
                .map(|_| {
                    if r.random_bool(density) {
                        r.random_range(1..=max)
                    } else {
                        0
                    }
                })
                .collect();
            Frame::new(shape, data).unwrap()
        })
        .collect()
}

/// Every layer's per-step trace of one inference of `frames`.
fn traced(eng: &Engine, frames: &[Frame]) -> Vec<StepTrace> {
    let mask = eng.trace_mask(None).unwrap();
    let r = eng
        .simulate_traced(Stimulus::Steps(frames), false, &mask)
        .unwrap();
    r.step_traces.into_iter().map(Option::unwrap).collect()
}

/// `y = W x` for a `[out, in]` integer matrix.
fn matvec(w: &[i32], x: &[i64], out: usize) -> Vec<i64> {
    let n = x.len();
    (0..out)
        .map(|o| (0..n).map(|i| w[o * n + i] as i64 * x[i]).sum())
        .collect()
}

/// Lava's Dense + LIF, two layers, random input spikes over 100 steps: the engine's spikes,
/// u and v at every step equal a reference integrator written here from Lava 0.10's
/// bit-accurate LIF (`PyLifModelBitAcc`): `u = trunc0(u * (4096 - du - 1) / 4096) + (a << 6)`,
/// `v = trunc0(v * (4096 - dv) / 4096) + u + bias`, a spike when `v > vth << 6` (v then 0),
/// each Dense delivering what it received one step later.
#[test]
fn lava_dense_lif_two_layers_per_step() {
    let chip = chip::load("loihi2").unwrap();
    let mut l1 = layer("fc1", linear(12), lif());
    let mut l2 = layer("fc2", linear(5), lif());
    // A current that keeps part of itself, so that u has a history to get wrong.
    for l in [&mut l1, &mut l2] {
        l.neuron = neurochip::model::Neuron::Lif {
            du: 1024,
            dv: 205,
            vth: 16,
            bias_mant: 0,
            bias_exp: 0,
        };
    }
    let net = network("lava2", Shape::new(1, 1, 20), vec![l1, l2], 7, |_, r| {
        r.random_range(-3..=8) as f32
    });
    let t = 100;
    let input = frames(8, net.input, t, 0.3, 1);
    let eng = engine(&chip, &net, &RunOptions::default());
    let got = traced(&eng, &input);
    let hw = eng.hw();
    let trunc0 = |p: i64| p.signum() * (p.abs() >> 12);
    // Per layer: (delayed input, u, v).
    let mut state: Vec<(Vec<i64>, Vec<i64>, Vec<i64>)> = hw
        .layers
        .iter()
        .map(|l| {
            (
                vec![0; l.neurons()],
                vec![0; l.neurons()],
                vec![0; l.neurons()],
            )
        })
        .collect();
    let mut total_spikes = 0;
    for (step, frame) in input.iter().enumerate() {
        let mut x: Vec<i64> = frame.data.iter().map(|&v| i64::from(v != 0)).collect();
        for (l, h) in hw.layers.iter().enumerate() {
            let HwNeuron::Lif(p) = h.neuron else {
                panic!("LIF expected")
            };
            let a_now = matvec(&h.weight, &x, h.neurons());
            let (delay, u, v) = &mut state[l];
            let a = std::mem::replace(delay, a_now);
            let mut s = vec![0i64; h.neurons()];
            for i in 0..h.neurons() {
                let a = if p.weight_exp >= 0 {
                    a[i] << p.weight_exp
                } else {
                    a[i] >> -p.weight_exp
                };
                u[i] = trunc0(u[i] * (4096 - p.du as i64 - 1)) + (a << 6);
                v[i] = trunc0(v[i] * (4096 - p.dv as i64)) + u[i] + p.bias;
                if v[i] > p.vth << 6 {
                    v[i] = 0;
                    s[i] = 1;
                }
            }
            let g = &got[l];
            let n = h.neurons();
            let row = |f: &[i64]| StepTrace::row(f, n, step).to_vec();
            assert_eq!(row(&g.u), *u, "layer {l} u, step {step}");
            assert_eq!(row(&g.v), *v, "layer {l} v, step {step}");
            let spikes: Vec<i64> = StepTrace::row(&g.spikes, n, step)
                .iter()
                .map(|&k| k as i64)
                .collect();
            assert_eq!(spikes, s, "layer {l} spikes, step {step}");
            assert_eq!(StepTrace::row(&g.events_out, n, step), &s[..]);
            total_spikes += s.iter().sum::<i64>();
            x = s;
        }
    }
    assert!(
        total_spikes > 50,
        "too quiet to test: {total_spikes} spikes"
    );
    assert_eq!(got[0].steps, t);
}

/// sinabs's multi-spike IF over a sequence of frames in one inference: `v += W x`,
/// `n = floor(v / thr)` spikes when `v > 0`, `v -= n thr`, `v = max(v, min_v)`; the next layer
/// reads the spike counts in the same step.
#[test]
fn sinabs_multi_frame_per_step() {
    let chip = chip::load("speck2f").unwrap();
    let layers = vec![
        layer("fc1", linear(10), msif(1.0)),
        layer("fc2", linear(4), msif(1.0)),
    ];
    let net = network("sinabs2", Shape::new(1, 4, 4), layers, 3, |_, r| {
        r.random_range(-0.5..1.0)
    });
    let input = frames(4, net.input, 12, 0.4, 3);
    let opts = RunOptions {
        dynapcnn_rule: DynapRule::Sinabs,
        ..RunOptions::default()
    };
    let eng = engine(&chip, &net, &opts);
    let got = traced(&eng, &input);
    let hw = eng.hw();
    let mut v: Vec<Vec<i64>> = hw.layers.iter().map(|l| vec![0; l.neurons()]).collect();
    let mut total = 0;
    for (step, frame) in input.iter().enumerate() {
        let mut x: Vec<i64> = frame.data.iter().map(|&c| c as i64).collect();
        for (l, h) in hw.layers.iter().enumerate() {
            let HwNeuron::If(p) = h.neuron else {
                panic!("IF expected")
            };
            let thr = p.threshold as i64;
            let cur = matvec(&h.weight, &x, h.neurons());
            let mut s = vec![0i64; h.neurons()];
            for i in 0..h.neurons() {
                let mut y = v[l][i] + cur[i];
                if y > 0 {
                    s[i] = y / thr;
                    y -= s[i] * thr;
                }
                v[l][i] = y.max(p.min_v as i64);
            }
            let n = h.neurons();
            assert_eq!(
                StepTrace::row(&got[l].v, n, step),
                &v[l][..],
                "layer {l} v, step {step}"
            );
            let spikes: Vec<i64> = StepTrace::row(&got[l].spikes, n, step)
                .iter()
                .map(|&k| k as i64)
                .collect();
            assert_eq!(spikes, s, "layer {l} spikes, step {step}");
            assert_eq!(got[l].synops[step] > 0, x.iter().any(|&c| c > 0));
            total += s.iter().sum::<i64>();
            x = s;
        }
    }
    assert!(total > 20, "too quiet to test: {total} spikes");
    assert!(got[0].u.is_empty(), "u is Loihi's only");
}

/// The chip rule keeps its state from step to step within an inference: one input event per
/// step into a weight-1 neuron with threshold 2 fires on every second event.
#[test]
fn dynapcnn_chip_rule_carries_state_over_steps() {
    let chip = chip::load("speck2f").unwrap();
    let layers = vec![layer("a", linear(1), msif(2.0))];
    let net = network("one", Shape::new(1, 1, 1), layers, 0, |_, _| 1.0);
    let eng = engine(&chip, &net, &RunOptions::default());
    let input: Vec<Frame> = [1, 1, 1, 3, 0]
        .iter()
        .map(|&c| Frame::new(net.input, vec![c]).unwrap())
        .collect();
    let t = &traced(&eng, &input)[0];
    // The weight and threshold quantise by the same scale: v counts events mod 2.
    let HwNeuron::If(p) = eng.hw().layers[0].neuron else {
        panic!("IF expected")
    };
    let w = eng.hw().layers[0].weight[0] as i64;
    assert_eq!(p.threshold as i64, 2 * w);
    assert_eq!(t.spikes, vec![0, 1, 0, 2, 0]);
    assert_eq!(t.v, vec![w, 0, w, 0, 0]);
    assert_eq!(t.synops, vec![1, 1, 1, 3, 0]);
    assert_eq!(t.events_out, vec![0, 1, 0, 2, 0]);
}

/// The engine's trace equals the dense reference's at every step, with a different input
/// frame at each step, on every chip family's ball network.
#[test]
fn engine_trace_equals_dense_at_every_step() {
    let sinabs = RunOptions {
        dynapcnn_rule: DynapRule::Sinabs,
        ..RunOptions::default()
    };
    let cases: Vec<(&str, Network, RunOptions, usize)> = vec![
        ("speck2f", ball_dynapcnn(1), sinabs, 6),
        ("loihi2", ball_loihi2(3), RunOptions::default(), 12),
        ("akd1000", ball_akida(4), RunOptions::default(), 1),
    ];
    for (chip, net, opts, n) in cases {
        let chip = chip::load(chip).unwrap();
        let eng = engine(&chip, &net, &opts);
        let input: Vec<Frame> = (0..n).map(|k| random_frame(50 + k as u64, 0.1)).collect();
        let got = traced(&eng, &input);
        let (finals, want) = dense::run_steps(eng.hw(), &input).unwrap();
        let mut active = 0;
        for (l, (g, w)) in got.iter().zip(&want).enumerate() {
            let what = format!("{} layer {l}", net.name);
            assert_eq!(g.steps, n, "{what}");
            assert_eq!(g.spikes, w.spikes, "{what} spikes");
            assert_eq!(g.v, w.v, "{what} v");
            assert_eq!(g.u, w.u, "{what} u");
            assert_eq!(g.events_out, w.events_out, "{what} events_out");
            assert_eq!(g.synops.len(), n, "{what}");
            active += g.events_out.iter().filter(|&&x| x != 0).count();
            // The per-step rows add up to the run's totals.
            let last = StepTrace::row(&g.v, g.neurons, n - 1);
            assert_eq!(last, &finals[l].state[..], "{what} final state");
        }
        assert!(active > 0, "{}: no activity", net.name);
    }
}

/// N equal frames as N steps are exactly today's run of one frame repeated for N steps; and
/// tracing (all layers or some) changes no figure of the result.
#[test]
fn equal_steps_equal_repeated_frame_and_tracing_changes_nothing() {
    let cases: Vec<(&str, Network, usize)> = vec![
        ("speck2f", ball_dynapcnn(2), 4),
        ("loihi2", ball_loihi2(5), 20),
        ("akd1000", ball_akida(6), 1),
    ];
    for (chip, net, n) in cases {
        let chip = chip::load(chip).unwrap();
        let opts = RunOptions {
            steps: n,
            ..RunOptions::default()
        };
        let eng = engine(&chip, &net, &opts);
        let f = ball_frame(30.0, 33.0);
        let repeated = eng.simulate(&f, true).unwrap();
        let same = vec![f.clone(); n];
        let mask = eng.trace_mask(None).unwrap();
        let stepped = eng
            .simulate_traced(Stimulus::Steps(&same), true, &mask)
            .unwrap();
        // The one difference: the real time the input stands for (n windows against one).
        assert_eq!(repeated.stats.period_ps, 1_000_000_000);
        assert_eq!(stepped.stats.period_ps, n as u64 * 1_000_000_000);
        let stats = neurochip::report::FrameStats {
            period_ps: repeated.stats.period_ps,
            ..stepped.stats.clone()
        };
        assert_eq!(stats, repeated.stats, "{}", net.name);
        assert_eq!(stepped.traces, repeated.traces, "{}", net.name);
        let some = eng
            .trace_mask(Some(&[eng.hw().layers[1].name.clone()]))
            .unwrap();
        let partial = eng
            .simulate_traced(Stimulus::Repeat(&f), false, &some)
            .unwrap();
        assert_eq!(partial.stats, repeated.stats, "{}", net.name);
        assert!(partial.step_traces[0].is_none() && partial.step_traces[1].is_some());
        // Per-step spikes sum to the run's spike counts.
        for (l, t) in stepped.step_traces.iter().enumerate() {
            let t = t.as_ref().unwrap();
            if t.spikes.is_empty() {
                continue;
            }
            let mut sum = vec![0u64; t.neurons];
            for row in t.spikes.chunks(t.neurons) {
                for (a, &b) in sum.iter_mut().zip(row) {
                    *a += b as u64;
                }
            }
            assert_eq!(sum, repeated.traces[l].spikes, "{} layer {l}", net.name);
        }
    }
}

#[test]
fn step_input_errors() {
    let chip = chip::load("akd1000").unwrap();
    let net = ball_akida(1);
    let eng = engine(&chip, &net, &RunOptions::default());
    let f = random_frame(1, 0.1);
    let two = vec![f.clone(), f];
    let e = eng
        .simulate_traced(Stimulus::Steps(&two), false, &[])
        .unwrap_err();
    assert!(e.to_string().contains("stateless"), "{e}");
    let e = eng
        .simulate_traced(Stimulus::Steps(&[]), false, &[])
        .unwrap_err();
    assert!(e.to_string().contains("no input steps"), "{e}");
    let e = eng.trace_mask(Some(&["nope".to_string()])).unwrap_err();
    assert!(e.to_string().contains("no hardware layer `nope`"), "{e}");
    assert!(e.to_string().contains("conv1"), "{e}");
}

// --- The command line: `run --input-steps`, `--trace`, `--trace-out`, `--trace-layers`.

use crate::common::{neurochip, npy_u8, tempdir};

fn run_json(args: &[&str]) -> serde_json::Value {
    let r = neurochip(args);
    assert_eq!(r.code, 0, "{}", r.stderr);
    serde_json::from_str(&r.stdout).unwrap()
}

/// Removes the keys that name where the input came from and every trace.
fn without(mut v: serde_json::Value, keys: &[&str]) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value, keys: &[&str]) {
        match v {
            serde_json::Value::Object(m) => {
                for k in keys {
                    m.remove(*k);
                }
                m.values_mut().for_each(|x| strip(x, keys));
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(|x| strip(x, keys)),
            _ => {}
        }
    }
    strip(&mut v, keys);
    v
}

/// A ball-like binary 64 x 64 frame.
fn ball_px(cx: f64, cy: f64) -> Vec<u8> {
    ball_frame(cx, cy).data.iter().map(|&v| v as u8).collect()
}

#[test]
fn cli_input_steps_of_equal_frames_equal_the_repeated_frame() {
    let d = tempdir("input-steps");
    let px = ball_px(30.0, 31.0);
    let one = d.join("one.npy");
    let four = d.join("four.npy");
    std::fs::write(&one, npy_u8(&[64, 64], &px)).unwrap();
    std::fs::write(&four, npy_u8(&[4, 64, 64], &px.repeat(4))).unwrap();
    for chip in [
        &["--chip", "speck2f"][..],
        &["--chip", "loihi2", "--model", "models/ball-loihi2.toml"][..],
    ] {
        let mut a = vec![
            "run",
            "--json",
            "--per-inference",
            "--input",
            one.to_str().unwrap(),
            "--steps",
            "4",
        ];
        a.extend_from_slice(chip);
        let mut b = vec![
            "run",
            "--json",
            "--input",
            four.to_str().unwrap(),
            "--input-steps",
            "--per-inference",
        ];
        b.extend_from_slice(chip);
        let (ra, rb) = (run_json(&a), run_json(&b));
        assert_eq!(rb["steps"], 4);
        assert_eq!(rb["inferences"].as_array().unwrap().len(), 1);
        // The one difference: the real time the input stands for, one 1 ms frame shown
        // 4 times against four 1 ms windows.
        assert_eq!(ra["realtime"]["frame_period_us"], 1000.0);
        assert_eq!(rb["realtime"]["frame_period_us"], 4000.0);
        assert_eq!(
            without(ra, &["input", "realtime"]),
            without(rb, &["input", "realtime"]),
            "{chip:?}"
        );
    }
    // A .npy's frames are all its own: 30 steps without --frames, the first N with it.
    let thirty = d.join("thirty.npy");
    std::fs::write(&thirty, npy_u8(&[30, 64, 64], &px.repeat(30))).unwrap();
    let t = thirty.to_str().unwrap();
    let v = run_json(&["run", "--json", "--input", t, "--input-steps"]);
    assert_eq!(v["steps"], 30);
    let v = run_json(&[
        "run",
        "--json",
        "--input",
        t,
        "--input-steps",
        "--frames",
        "7",
    ]);
    assert_eq!(v["steps"], 7);
    // Without --input-steps the four frames are four inferences.
    let v = run_json(&[
        "run",
        "--json",
        "--per-inference",
        "--input",
        four.to_str().unwrap(),
    ]);
    assert_eq!(v["inferences"].as_array().unwrap().len(), 4);
    // --steps must agree with the input.
    let r = neurochip(&[
        "run",
        "--input",
        four.to_str().unwrap(),
        "--input-steps",
        "--steps",
        "3",
    ]);
    assert_eq!(r.code, 2, "{}", r.stdout);
    assert!(
        r.stderr.contains("--steps 3") && r.stderr.contains("4 steps"),
        "{}",
        r.stderr
    );
}

#[test]
fn cli_trace_reports_every_step_and_changes_nothing_else() {
    let d = tempdir("trace-json");
    let frames: Vec<u8> = (0..5)
        .flat_map(|k| ball_px(20.0 + 3.0 * k as f64, 32.0))
        .collect();
    let f = d.join("moving.npy");
    std::fs::write(&f, npy_u8(&[5, 64, 64], &frames)).unwrap();
    let base = [
        "run",
        "--json",
        "--per-inference",
        "--input",
        f.to_str().unwrap(),
        "--input-steps",
    ];
    let plain = run_json(&base);
    let mut a = base.to_vec();
    a.push("--trace");
    let traced = run_json(&a);
    assert_eq!(without(traced.clone(), &["trace"]), plain);
    let layers = traced["inferences"][0]["layers"].as_array().unwrap();
    assert_eq!(layers.len(), 4);
    let mut total = 0;
    for (l, sizes) in layers
        .iter()
        .zip([(3600, 900), (676, 144), (64, 64), (128, 128)])
    {
        let t = &l["trace"];
        let (n, m) = sizes;
        for field in ["spikes", "v"] {
            let rows = t[field].as_array().unwrap();
            assert_eq!(rows.len(), 5, "{} {field}", l["name"]);
            assert!(rows.iter().all(|r| r.as_array().unwrap().len() == n));
        }
        assert!(t.get("u").is_none(), "u is Loihi's only");
        assert_eq!(t["synops"].as_array().unwrap().len(), 5);
        let out = t["events_out"].as_array().unwrap();
        assert!(out.iter().all(|r| r.as_array().unwrap().len() == m));
        // The per-step synops add up to the layer's total.
        let syn: u64 = t["synops"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap())
            .sum();
        assert_eq!(syn, l["synops"].as_u64().unwrap(), "{}", l["name"]);
        total += syn;
    }
    assert!(total > 0);
    // Loihi: u is there.
    let v = run_json(&[
        "run",
        "--json",
        "--chip",
        "loihi2",
        "--model",
        "models/ball-loihi2.toml",
        "--frames",
        "1",
        "--steps",
        "3",
        "--trace-layers",
        "fc1",
    ]);
    let ls = v["inferences"][0]["layers"].as_array().unwrap();
    assert!(ls[0].get("trace").is_none());
    assert_eq!(ls[2]["trace"]["u"].as_array().unwrap().len(), 3);
}

/// Reads an integer `.npy` file as (shape, values).
fn read_npy(path: &std::path::Path) -> (Vec<u64>, Vec<i64>) {
    let npy = npyz::NpyFile::new(std::fs::File::open(path).unwrap()).unwrap();
    let shape = npy.shape().to_vec();
    let vals = match npy.dtype() {
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Uint && t.size_field() == 4 => {
            npy.into_vec::<u32>()
                .unwrap()
                .into_iter()
                .map(i64::from)
                .collect()
        }
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Uint => npy
            .into_vec::<u64>()
            .unwrap()
            .into_iter()
            .map(|x| x as i64)
            .collect(),
        _ => npy.into_vec::<i64>().unwrap(),
    };
    (shape, vals)
}

#[test]
fn cli_trace_out_writes_the_same_as_npy() {
    let d = tempdir("trace-out");
    let out = d.join("traces");
    let args = [
        "run",
        "--json",
        "--frames",
        "2",
        "--steps",
        "3",
        "--trace",
        "--trace-out",
        out.to_str().unwrap(),
        "--trace-layers",
        "conv2,fc2",
    ];
    let v = run_json(&args);
    for i in 0..2 {
        let layers = v["inferences"][i]["layers"].as_array().unwrap();
        assert!(layers[0].get("trace_files").is_none());
        for l in [&layers[1], &layers[3]] {
            let name = l["name"].as_str().unwrap();
            for field in ["spikes", "v", "synops", "events_out"] {
                let path = out.join(format!("{i}_{name}_{field}.npy"));
                assert_eq!(l["trace_files"][field], path.to_str().unwrap());
                let (shape, vals) = read_npy(&path);
                let want: Vec<i64> = match &l["trace"][field] {
                    serde_json::Value::Array(rows) if rows[0].is_array() => {
                        assert_eq!(
                            shape,
                            vec![rows.len() as u64, rows[0].as_array().unwrap().len() as u64]
                        );
                        rows.iter()
                            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_i64().unwrap()))
                            .collect()
                    }
                    serde_json::Value::Array(xs) => {
                        assert_eq!(shape, vec![xs.len() as u64]);
                        xs.iter().map(|x| x.as_i64().unwrap()).collect()
                    }
                    other => panic!("{other}"),
                };
                assert_eq!(vals, want, "{i} {name} {field}");
            }
        }
    }
    // Without --trace the arrays stay out of the JSON; only the paths are there.
    let args: Vec<&str> = args.iter().copied().filter(|a| *a != "--trace").collect();
    let v = run_json(&args);
    let l = &v["inferences"][0]["layers"][1];
    assert!(l.get("trace").is_none() && l.get("trace_files").is_some());
    // An unknown layer is a usage error naming the layers there are.
    let r = neurochip(&["run", "--frames", "1", "--trace-layers", "conv9"]);
    assert_eq!(r.code, 2, "{}", r.stdout);
    assert!(
        r.stderr.contains("conv9") && r.stderr.contains("fc2"),
        "{}",
        r.stderr
    );
}

/// Loihi `bias_mant` per neuron (conv1) and per channel (conv2) runs in the engine as in
/// the dense reference, at every step, on the 5-core sequential layout and on the
/// mapper's spatial tiles; and the biases change the run (some neurons fire from their
/// bias alone), so the comparison is not of two silent networks.
#[test]
fn loihi_per_neuron_bias_engine_equals_dense() {
    let chip = chip::load("loihi2").unwrap();
    let mut net = ball_loihi2(3);
    let with_bias = |net: &mut Network, name: &str, values: Vec<i64>| {
        let l = net.index_of(name).unwrap();
        let layer = &mut net.layers[l];
        if let neurochip::model::Neuron::Lif {
            bias_mant,
            bias_exp,
            ..
        } = &mut layer.neuron
        {
            *bias_mant = values[0];
            *bias_exp = 3;
        }
        layer.channel.bias_mant = Some(values);
    };
    let plain = net.clone();
    // conv1: 8 x 30 x 30 neurons, a few strongly positive (they fire with no input), most
    // zero, some negative; conv2: one value per channel.
    let n1 = net.layers[net.index_of("conv1").unwrap()].out_shape.len();
    let per_neuron: Vec<i64> = (0..n1 as i64)
        .map(|i| match i % 13 {
            0 => 400,
            1 | 2 => -(i % 97),
            _ => 0,
        })
        .collect();
    with_bias(&mut net, "conv1", per_neuron);
    with_bias(&mut net, "conv2", (0..16).map(|c| c * 7 - 50).collect());
    let input: Vec<Frame> = (0..8).map(|k| random_frame(70 + k as u64, 0.1)).collect();
    let placement = neurochip::map::map(&chip, &net, &Default::default());
    assert!(placement.ok, "{:?}", placement.violations);
    let layouts = [
        Layout::sequential(&chip, &net).unwrap(),
        neurochip::experiment::layout_of(&chip, &net, &placement).unwrap(),
    ];
    for (k, layout) in layouts.iter().enumerate() {
        let eng = Engine::new(&chip, &net, layout, &RunOptions::default()).unwrap();
        let got = traced(&eng, &input);
        let (_, want) = dense::run_steps(eng.hw(), &input).unwrap();
        for (l, (g, w)) in got.iter().zip(&want).enumerate() {
            let what = format!("layout {k} layer {l}");
            assert_eq!(g.spikes, w.spikes, "{what} spikes");
            assert_eq!(g.v, w.v, "{what} v");
            assert_eq!(g.u, w.u, "{what} u");
        }
    }
    let biased = traced(&engine(&chip, &net, &RunOptions::default()), &input);
    let unbiased = traced(&engine(&chip, &plain, &RunOptions::default()), &input);
    let total = |t: &StepTrace| t.spikes.iter().map(|&x| x as u64).sum::<u64>();
    assert!(
        total(&biased[0]) > total(&unbiased[0]),
        "conv1's positive biases add spikes: {} vs {}",
        total(&biased[0]),
        total(&unbiased[0])
    );
    assert_ne!(biased[1].v, unbiased[1].v, "conv2's channel biases move v");
}

/// A per-neuron `bias_mant` whose `<< bias_exp` leaves the 24-bit state is refused by
/// `Engine::new` with the layer's name, as a uniform one is.
#[test]
fn loihi_per_neuron_bias_out_of_range_is_an_error() {
    let chip = chip::load("loihi2").unwrap();
    let mut net = ball_loihi2(3);
    let l = net.index_of("conv2").unwrap();
    if let neurochip::model::Neuron::Lif { bias_exp, .. } = &mut net.layers[l].neuron {
        *bias_exp = 24;
    }
    net.layers[l].channel.bias_mant = Some((0..16).map(|c| c % 2).collect());
    let layout = Layout::sequential(&chip, &net).unwrap();
    let Err(e) = Engine::new(&chip, &net, &layout, &RunOptions::default()) else {
        panic!("a bias beyond 24 bits was accepted");
    };
    let e = e.to_string();
    assert!(e.contains("conv2") && e.contains("24-bit"), "{e}");
}
