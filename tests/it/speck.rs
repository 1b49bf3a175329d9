//! DynapCNN / Speck as the chip behaves (issue 11): state carried between frames, the bias
//! as a leak on the slow clock, the congestion balancer and output decimator, the
//! ceiling's queue, and depth-first event order. Every expected number is worked out by
//! hand from the quantised integers, which each test checks first.

use std::path::PathBuf;

use neurochip::chip::{self, ChipSpec};
use neurochip::engine::{Engine, Frame, InitState, Layout, Leak, RunOptions};
use neurochip::model::{infer_shapes, Layer, Network, Shape, Tensor};
use neurochip::neuron::HwNeuron;
use neurochip::report::RunReport;

use crate::nets::{layer, linear, msif};

/// A linear IF layer (threshold 1, `min_v` -1) reading `inputs` (empty: the network input),
/// with weights `[out][in]` and an optional bias.
fn lin(name: &str, inputs: Vec<usize>, w: Vec<Vec<f32>>, bias: Option<Vec<f32>>) -> Layer {
    let mut l = layer(name, linear(w.len()), msif(1.0));
    l.inputs = inputs;
    if let neurochip::model::Op::Linear(op) = &mut l.op {
        op.bias = bias.is_some();
    }
    l.weight = Some(Tensor {
        shape: vec![w.len(), w[0].len()],
        data: w.concat(),
    });
    l.bias = bias;
    l
}

fn net(input: Shape, mut layers: Vec<Layer>) -> Network {
    infer_shapes(&PathBuf::from("hand"), input, &mut layers).unwrap();
    Network {
        name: "hand".into(),
        source: PathBuf::from("hand.toml"),
        input,
        input_spec: Default::default(),
        readout: Default::default(),
        layers,
        seed: None,
    }
}

fn engine(chip: &ChipSpec, n: &Network, opts: &RunOptions) -> Engine {
    let layout = Layout::sequential(chip, n).unwrap();
    Engine::new(chip, n, &layout, opts).unwrap()
}

fn frame(shape: Shape, data: Vec<u32>) -> Frame {
    Frame::new(shape, data).unwrap()
}

/// `(weights, bias, threshold, min_v)` of hardware layer `l` after quantisation.
fn quantised(e: &Engine, l: usize) -> (Vec<i32>, Vec<i32>, i32, i32) {
    let hw = &e.hw().layers[l];
    let HwNeuron::If(p) = hw.neuron else {
        panic!("not IF")
    };
    (hw.weight.clone(), hw.bias.clone(), p.threshold, p.min_v)
}

fn out_counts(r: &RunReport) -> Vec<Vec<i64>> {
    r.inferences
        .iter()
        .map(|i| i.output.counts.clone())
        .collect()
}

/// One neuron, weight 0.6: an event brings it to 127 of a threshold of 212. Carried from
/// frame to frame (the chip), the second frame's event reaches 254 and fires, leaving 42;
/// reset per frame (a host rewriting the states), neither frame fires.
#[test]
fn carried_state_changes_the_second_frame() {
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(input, vec![lin("a", vec![], vec![vec![0.6]], None)]);
    let frames = vec![frame(input, vec![1]), frame(input, vec![1])];
    let carry = RunOptions {
        carry_state: true,
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &carry);
    assert_eq!(quantised(&e, 0), (vec![127], vec![0], 212, -212));
    let r = e.run(&frames).unwrap();
    assert_eq!(out_counts(&r), vec![vec![0], vec![1]]);
    assert!(!r.state.as_ref().unwrap().reset_per_frame);
    let (first, c) = e.simulate_from(&frames[0], true, 0, None).unwrap();
    assert_eq!(first.traces[0].state, vec![127]);
    let (second, _) = e.simulate_from(&frames[1], true, 1, Some(&c)).unwrap();
    assert_eq!(second.traces[0].state, vec![42]);
    assert_eq!(second.traces[0].spikes, vec![1]);

    let e = engine(&chip, &n, &RunOptions::default());
    let r = e.run(&frames).unwrap();
    assert_eq!(out_counts(&r), vec![vec![0], vec![0]]);
    assert!(r.state.as_ref().unwrap().reset_per_frame);
}

/// Random initial states (sinabs #148) are drawn per frame from the seed: the same report
/// for any thread count, different from rest, and different for another seed.
#[test]
fn random_initial_states_are_seeded_and_thread_independent() {
    let chip = chip::load("speck2f").unwrap();
    let n = crate::nets::ball_dynapcnn(1);
    let frames: Vec<Frame> = (0..6)
        .map(|i| crate::nets::ball_frame(20.0 + 3.0 * i as f64, 30.0))
        .collect();
    let opts = |seed, init_state| RunOptions {
        seed,
        init_state,
        ..RunOptions::default()
    };
    let run = |o: &RunOptions, threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| engine(&chip, &n, o).run(&frames).unwrap())
    };
    let key = |r: &RunReport| serde_json::to_string(&r.inferences).unwrap();
    let a = run(&opts(7, InitState::Random), 1);
    assert_eq!(key(&a), key(&run(&opts(7, InitState::Random), 2)));
    assert_ne!(key(&a), key(&run(&opts(7, InitState::Zero), 1)));
    assert_ne!(key(&a), key(&run(&opts(8, InitState::Random), 1)));
    // Carried state: one random start, then a sequential stream.
    let mut c = opts(7, InitState::Random);
    c.carry_state = true;
    assert_eq!(key(&run(&c, 1)), key(&run(&c, 2)));
}

/// Three neurons with biases -0.25, 0.5, 0.25 (-32, 64, 32 at scale 127), a 2 kHz slow
/// clock (a tick every 500 us) and three 1 ms frames of one event (weights 1, 0, -1:
/// 127, 0, -127) as one stream: ticks at 0.5, 1.0, 1.5, 2.0 and 2.5 ms, a tick at a
/// frame's start served before its events. By hand (threshold 127, min_v -127):
/// frame 0: event [127, 0, -127] (n0 fires -> 0), tick [-32, 64, -95];
/// frame 1: tick [-64, 128 (n1 fires) -> 1, -63], event [63, 1, -127], tick [31, 65, -95];
/// frame 2: tick [-1, 129 (n1 fires) -> 2, -63], event [126, 2, -127], tick [94, 66, -95].
#[test]
fn bias_leaks_on_every_neuron_each_tick() {
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(
        input,
        vec![lin(
            "a",
            vec![],
            vec![vec![1.0], vec![0.0], vec![-1.0]],
            Some(vec![-0.25, 0.5, 0.25]),
        )],
    );
    let opts = RunOptions {
        carry_state: true,
        leak: Leak::All,
        slow_clock_hz: Some(2000.0),
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &opts);
    assert_eq!(
        quantised(&e, 0),
        (vec![127, 0, -127], vec![-32, 64, 32], 127, -127)
    );
    let frames = vec![frame(input, vec![1]); 3];
    let mut carry = None;
    let mut states = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let (r, c) = e.simulate_from(f, true, i as u64, carry.as_ref()).unwrap();
        states.push((r.traces[0].state.clone(), r.traces[0].spikes.clone()));
        carry = Some(c);
    }
    assert_eq!(
        states,
        vec![
            (vec![-32, 64, -95], vec![1, 0, 0]),
            (vec![31, 65, -95], vec![0, 1, 0]),
            (vec![94, 66, -95], vec![0, 1, 0]),
        ]
    );
    let r = e.run(&frames).unwrap();
    assert_eq!(
        out_counts(&r),
        vec![vec![1, 0, 0], vec![0, 1, 0], vec![0, 1, 0]]
    );
    let st = r.state.as_ref().unwrap();
    assert_eq!(st.leak_layers, vec!["a".to_string()]);
    assert_eq!(st.slow_clock_hz, Some(2000.0));
    // 5 ticks x 3 neurons; plus 3 synops per event (the chip rule's updates).
    assert_eq!(st.leak_updates, 15);
    assert_eq!(r.neuron_updates, 15 + 9);
    assert_eq!(r.synops, 9);
    assert_eq!(r.spikes, 3);
    // speck2f: leak 10 pJ per neuron and tick, spike 10 pJ, neuron update 0 pJ.
    assert!((r.energy.neuron_uj - (15.0 * 10.0 + 3.0 * 10.0) * 1e-6).abs() < 1e-12);
    // Frame 0: the event (373 + 3 x 1 + 2 ns for its spike) ends long before the tick at
    // 500 us, which costs 3 x 1 ns: the frame ends at 500.003 us. Frame 1: the tick at 0
    // (3 ns + a spike's 2 ns), then the event (376 ns), then the tick at 500 us.
    let lat: Vec<f64> = r.inferences.iter().map(|i| i.latency_us).collect();
    for l in &lat {
        assert!((l - 500.003).abs() < 1e-9, "{lat:?}");
    }
    // Reset per frame: ticks still fall where the stream's clock puts them (frame 0: one,
    // frames 1 and 2: two each), on states that start at rest every frame.
    let once = RunOptions {
        carry_state: false,
        ..opts.clone()
    };
    let r = engine(&chip, &n, &once).run(&frames).unwrap();
    assert_eq!(r.state.as_ref().unwrap().leak_updates, 15);
    // Frame 1 from rest: tick [-32, 64, 32], event [95, 64, -95], tick [63, 128 fires, -63].
    assert_eq!(out_counts(&r)[1], vec![0, 1, 0]);
}

/// With leak off, reset per frame and no overload options, the chip rule gives what it gave
/// before those existed, whichever way a frame is started (placed anywhere in the stream);
/// and switching leak on for layers without a bias changes nothing.
#[test]
fn leak_off_reset_per_frame_is_the_plain_chip_rule() {
    let chip = chip::load("speck2f").unwrap();
    for seed in 1..=3 {
        let n = crate::nets::ball_dynapcnn_w(seed, (-0.3, 0.6), (-0.5, 0.55));
        let frames: Vec<Frame> = (0..4)
            .map(|i| crate::nets::random_frame(seed * 10 + i, 0.04))
            .collect();
        let plain = engine(&chip, &n, &RunOptions::default());
        let leaky = engine(
            &chip,
            &n,
            &RunOptions {
                leak: Leak::All,
                slow_clock_hz: Some(1e5),
                ..RunOptions::default()
            },
        );
        for (i, f) in frames.iter().enumerate() {
            let a = plain.simulate(f, true).unwrap();
            let (b, _) = plain.simulate_from(f, true, 1000 + i as u64, None).unwrap();
            let (c, _) = leaky.simulate_from(f, true, i as u64, None).unwrap();
            assert_eq!(a.stats, b.stats);
            assert_eq!(a.traces, b.traces);
            assert_eq!(a.stats, c.stats);
            assert_eq!(a.traces, c.traces);
        }
    }
}

/// The congestion balancer drops an input event that arrives while its core is busy. Ten
/// events spread over 2 us arrive every 200 ns; each served one takes 373 + 1 + 2 ns (one
/// synop, one spike), so events 1, 3, 5, 7 and 9 find the core busy: 5 dropped, 5 served.
#[test]
fn balancer_drops_events_that_arrive_while_busy() {
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(input, vec![lin("a", vec![], vec![vec![1.0]], None)]);
    let opts = RunOptions {
        congestion_balancer: Some(true),
        spread_inputs: true,
        frame_us: 2.0,
        ..RunOptions::default()
    };
    let r = engine(&chip, &n, &opts)
        .run(&[frame(input, vec![10])])
        .unwrap();
    let st = r.state.as_ref().unwrap();
    assert_eq!(st.dropped_events, 5);
    assert_eq!(r.layers[0].counts.dropped_events, 5);
    assert_eq!(r.synops, 5);
    assert_eq!(r.output.counts, vec![5]);
    let off = RunOptions {
        congestion_balancer: Some(false),
        ..opts
    };
    let r = engine(&chip, &n, &off)
        .run(&[frame(input, vec![10])])
        .unwrap();
    assert_eq!(r.state.as_ref().unwrap().dropped_events, 0);
    assert_eq!(r.output.counts, vec![10]);
}

/// The output decimator passes 1 of 2^k spikes: a neuron firing on each of 8 events, k = 2,
/// passes the 4th and the 8th.
#[test]
fn decimator_passes_one_of_two_to_the_k() {
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(
        input,
        vec![
            lin("a", vec![], vec![vec![1.0]], None),
            lin("b", vec![0], vec![vec![1.0]], None),
        ],
    );
    let opts = RunOptions {
        decimate: Some(2),
        ..RunOptions::default()
    };
    let r = engine(&chip, &n, &opts)
        .run(&[frame(input, vec![8])])
        .unwrap();
    // Layer a fires 8 times and passes the 4th and 8th; b fires on both, but its own
    // counter only reaches 2 of 4: it passes none.
    assert_eq!(r.layers[0].counts.spikes, 8);
    assert_eq!(r.layers[0].counts.decimated_spikes, 6);
    assert_eq!(r.layers[1].counts.synops, 2);
    assert_eq!(r.layers[1].counts.spikes, 2);
    assert_eq!(r.layers[1].counts.decimated_spikes, 2);
    assert_eq!(r.output.counts, vec![0]);
    assert_eq!(r.state.as_ref().unwrap().decimated_spikes, 8);
}

/// A core cannot exceed its synop ceiling: at 1000 synops/s each synop takes 1 ms, so a
/// frame of three events (one synop each) keeps the core busy for 3 ms + 3 x (373 + 2) ns.
/// Carried as a stream, the next 1 ms frame starts behind that queue: its output is
/// delayed by the 2 ms + 1.125 us left over.
#[test]
fn the_synop_ceiling_queues_into_the_next_frame() {
    let mut chip = chip::load("speck2f").unwrap();
    chip.timing.max_synops_per_s_per_core = 1000.0;
    let input = Shape::new(1, 1, 1);
    let n = net(input, vec![lin("a", vec![], vec![vec![1.0]], None)]);
    let frames = vec![frame(input, vec![3]), frame(input, vec![1])];
    let opts = RunOptions {
        carry_state: true,
        ..RunOptions::default()
    };
    let r = engine(&chip, &n, &opts).run(&frames).unwrap();
    let lat: Vec<f64> = r.inferences.iter().map(|i| i.latency_us).collect();
    let first = 3.0 * (1000.0 + 0.375);
    assert!((lat[0] - first).abs() < 1e-6, "{lat:?}");
    assert!(
        (lat[1] - (first - 1000.0 + 1000.375)).abs() < 1e-6,
        "{lat:?}"
    );
    assert!(r.stalled);
    let once = engine(&chip, &n, &RunOptions::default())
        .run(&frames)
        .unwrap();
    assert!((once.inferences[1].latency_us - 1000.375).abs() < 1e-6);
}

/// Depth-first (the chip, and neurochip): each event's consequences reach the later layers
/// before the next event. Layer `a` (2 neurons) fires its neuron 0 on every input event;
/// `c` turns that into a spike at its neuron 1; `b` sums `a` and `c` with weights
/// +0.6, -0.6 (thresholds 1; at scale 211.67: +-127, threshold 212). With two events
/// spaced apart, `b` sees +, -, +, -: 127, 0, 127, 0, never firing. Breadth-first
/// (specksim: a layer finishes all its input before the next starts) `b` sees a's two
/// spikes first, +, +, -, -: 127, 254 (fires -> 42), -85, -212: one spike.
#[test]
fn depth_first_order_differs_from_breadth_first() {
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(
        input,
        vec![
            lin("a", vec![], vec![vec![1.0], vec![0.0]], None),
            lin("c", vec![0], vec![vec![0.0, 0.0], vec![1.0, 0.0]], None),
            lin("b", vec![0, 1], vec![vec![0.6, -0.6]], None),
        ],
    );
    let opts = RunOptions {
        spread_inputs: true,
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &opts);
    let (w, _, thr, min_v) = quantised(&e, 2);
    assert_eq!((w, thr, min_v), (vec![127, -127], 212, -212));
    let breadth = {
        let mut v = 0i32;
        let mut spikes = 0;
        for x in [127, 127, -127, -127] {
            v += x;
            if v >= thr {
                spikes += 1;
                v -= thr;
            }
            v = v.max(min_v);
        }
        spikes
    };
    assert_eq!(breadth, 1);
    let r = e.run(&[frame(input, vec![2])]).unwrap();
    assert_eq!(r.layers[0].counts.spikes, 2);
    assert_eq!(r.layers[1].counts.spikes, 2);
    assert_eq!(
        r.layers[2].counts.spikes, 0,
        "depth-first: + - + - never fires"
    );
    assert_eq!(r.output.counts, vec![0]);
}

/// A two-channel (polarity) model: conv 2 -> 4 3x3 s2 on 32 x 32, then linear 64.
const C2_MODEL: &str = r#"schema_version = 1
name = "c2"
[input]
shape = [2, 32, 32]
[weights]
seed = 5
[[layer]]
name = "conv1"
kind = "conv2d"
out_channels = 4
kernel = 3
stride = 2
neuron = { kind = "if", threshold = 0.2, reset = "subtract", min_v = -1.0 }
quant = { weight_bits = 8, signed = true }
[[layer]]
name = "flatten"
kind = "flatten"
[[layer]]
name = "fc"
kind = "linear"
out_features = 64
neuron = { kind = "if", threshold = 0.2, reset = "subtract", min_v = -1.0 }
quant = { weight_bits = 8, signed = true }
"#;

/// A two-channel (polarity) model runs on a recording: with host input, the ROI frames
/// carry one map per polarity; with DVS input, the 1280 x 720 camera is binned by 10 to the
/// DVS's 128 x 72 and pooled by 2 into 64 x 36, of which a 32 x 32 window is the model's
/// input (answers scored in camera pixels). The report says how state was treated.
#[test]
fn two_channel_model_runs_on_a_recording_from_host_or_dvs() {
    use crate::common::{neurochip, tempdir, write};
    let dir = tempdir("speck-2ch");
    let model = write(&dir, "c2.toml", C2_MODEL);
    let m = model.to_str().unwrap();
    for (src, extra) in [("host", &[][..]), ("dvs", &["--dvs-pool", "2"][..])] {
        let mut args = vec![
            "run",
            "--model",
            m,
            "--frames",
            "3",
            "--json",
            "--per-inference",
            "--input-source",
            src,
        ];
        args.extend_from_slice(extra);
        let r = neurochip(&args);
        assert_eq!(r.code, 0, "{src}: {}\n{}", r.stdout, r.stderr);
        let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        assert_eq!(v["placement"]["input_source"], src);
        assert_eq!(v["inferences_run"], 3);
        assert!(
            v["inferences"][0]["input_events"].as_u64().unwrap() > 0,
            "{src}"
        );
        assert_eq!(v["state"]["reset_per_frame"], false);
        assert_eq!(
            v["detection"]["frames"].as_u64().unwrap()
                + v["detection"]["silent_frames"].as_u64().unwrap(),
            3
        );
    }
    // DVS pooling the chip cannot do, and a model larger than the pooled DVS: errors.
    let r = neurochip(&[
        "run",
        "--model",
        m,
        "--input-source",
        "dvs",
        "--dvs-pool",
        "3",
    ]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("DVS pooling 3"), "{}", r.stderr);
    let r = neurochip(&[
        "run",
        "--model",
        m,
        "--input-source",
        "dvs",
        "--dvs-pool",
        "4",
    ]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        r.stderr.contains("32x18 image the DVS gives"),
        "{}",
        r.stderr
    );
}

/// `run --input-steps --input-source dvs`: each 1 ms window, one step, goes through the
/// DVS front end. A 256 x 256 camera bins by 2 into the DVS's 128 x 128; the 32 x 32 crop
/// sits at the image centre (48, 48). Window 0 has three ON events and one OFF event on
/// DVS pixel (50, 50) (crop pixel (2, 2)): counts 3 and 1, not binarised; window 1 has no
/// event; window 2 one OFF event on DVS pixel (70, 60) (crop (22, 12)); window 3 only an
/// event outside the crop. As steps of one inference the empty window is a step (time goes
/// on); as independent inferences it is skipped.
#[test]
fn dvs_front_end_feeds_input_steps() {
    use crate::common::{neurochip, tempdir, write};
    use neurochip::experiment::{load_inputs_from, load_step_inputs_from};
    use neurochip::map::InputSource;
    use neurochip::trace::writer::Evt3Writer;
    use neurochip::trace::{Event, Geometry};
    let dir = tempdir("speck-dvs-steps");
    let rec = dir.join("dvs.raw");
    let g = Geometry {
        width: 256,
        height: 256,
    };
    let mut w = Evt3Writer::new(std::fs::File::create(&rec).unwrap(), g).unwrap();
    let ev = |t_us, x, y, p| Event { t_us, x, y, p };
    for e in [
        ev(0, 100, 100, 1),
        ev(10, 100, 100, 1),
        ev(20, 101, 101, 1),
        ev(30, 100, 101, 0),
        ev(2500, 141, 120, 0),
        ev(3100, 0, 0, 1),
    ] {
        w.push(&e).unwrap();
    }
    w.finish().unwrap();
    let shape = Shape::new(2, 32, 32);
    let at = |c: usize, x: usize, y: usize| (c * 32 + y) * 32 + x;
    let steps = load_step_inputs_from(&rec, None, 4, shape, InputSource::Dvs, 1).unwrap();
    assert_eq!(steps.len(), 4);
    let nonzero = |d: &[u32]| -> Vec<(usize, u32)> {
        d.iter()
            .enumerate()
            .filter(|(_, &v)| v > 0)
            .map(|(i, &v)| (i, v))
            .collect()
    };
    assert_eq!(
        nonzero(&steps[0].frame.data),
        vec![(at(0, 2, 2), 1), (at(1, 2, 2), 3)]
    );
    assert!(nonzero(&steps[1].frame.data).is_empty());
    assert_eq!(nonzero(&steps[2].frame.data), vec![(at(0, 22, 12), 1)]);
    assert!(nonzero(&steps[3].frame.data).is_empty());
    let t: Vec<u64> = steps.iter().map(|i| i.t_start_us.unwrap()).collect();
    assert_eq!(t, vec![0, 1000, 2000, 3000]);
    assert!(steps
        .iter()
        .all(|i| i.scale == 2 && i.origin == Some((96, 96))));
    // Independent inferences take the windows with events in the crop only.
    let frames = load_inputs_from(&rec, None, 4, shape, InputSource::Dvs, 1).unwrap();
    let t: Vec<u64> = frames.iter().map(|i| i.t_start_us.unwrap()).collect();
    assert_eq!(t, vec![0, 2000]);

    let model = write(&dir, "c2.toml", C2_MODEL);
    let r = neurochip(&[
        "run",
        "--model",
        model.to_str().unwrap(),
        "--input",
        rec.to_str().unwrap(),
        "--input-source",
        "dvs",
        "--input-steps",
        "--frames",
        "3",
        "--json",
        "--per-inference",
    ]);
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["inferences_run"], 1);
    assert_eq!(v["steps"], 3);
    assert_eq!(v["placement"]["input_source"], "dvs");
    // 3 + 1 + 1 input events, each presented once, at its own step.
    assert_eq!(v["inferences"][0]["input_events"], 5);
}

/// `run` says, beside the detection error, which rule, how many steps and which state
/// treatment it was measured under; `--reset-per-frame` is reported in the JSON.
#[test]
fn run_prints_rule_steps_and_reset_mode() {
    use crate::common::neurochip;
    let r = neurochip(&["run", "--frames", "3"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let line = r
        .stdout
        .lines()
        .find(|l| l.contains("detection error"))
        .unwrap();
    assert!(
        line.contains("asynchronous_chip_rule, 1 step(s), state carried between frames"),
        "{line}"
    );
    let r = neurochip(&[
        "run",
        "--frames",
        "3",
        "--reset-per-frame",
        "--steps",
        "2",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["state"]["reset_per_frame"], true);
    assert_eq!(v["steps"], 2);
}

/// Bad DynapCNN options are usage errors (exit 2) that name the problem.
#[test]
fn bad_speck_options_are_named_errors() {
    use crate::common::neurochip;
    for (args, want) in [
        (&["--leak", "nosuch"][..], "no hardware layer `nosuch`"),
        (
            &["--leak", "all", "--slow-clock-hz", "0"][..],
            "slow clock of 0 Hz",
        ),
        (&["--decimate", "17"][..], "17"),
        (&["--init-state", "warm"][..], "warm"),
    ] {
        let mut a = vec!["run", "--frames", "2"];
        a.extend_from_slice(args);
        let r = neurochip(&a);
        assert_eq!(r.code, 2, "{args:?}: {}", r.stderr);
        assert!(r.stderr.contains(want), "{args:?}: {}", r.stderr);
    }
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]

    /// With leak off, state reset per frame and no overload option, the chip rule gives
    /// exactly what it gave before those options existed (`Engine::simulate`), wherever in
    /// the stream a frame is placed and whatever slow clock is set, biases or not.
    #[test]
    fn options_off_equal_the_plain_chip_rule(
        seed in 0u64..1000, f in 1usize..=6, k in 1usize..=4, bias in proptest::prelude::any::<bool>(),
        index in 0u64..5000, hz in 1.0f64..1e5, density in 0.02f64..0.3,
    ) {
        use rand::{RngExt, SeedableRng};
        let chip = chip::load("speck2f").unwrap();
        let mut n = crate::nets::network(
            "p",
            Shape::new(2, 12, 12),
            vec![
                layer("c1", crate::nets::conv(f, k, 1, neurochip::model::Padding::Explicit([1, 1])), msif(0.6)),
                layer("fl", neurochip::model::Op::Flatten, neurochip::model::Neuron::None),
                layer("fc", linear(10), msif(0.8)),
            ],
            seed,
            |_, r| r.random_range(-0.4..0.9),
        );
        if bias {
            for l in &mut n.layers {
                let out = match &mut l.op {
                    neurochip::model::Op::Conv2d(c) => { c.bias = true; c.out_channels }
                    neurochip::model::Op::Linear(c) => { c.bias = true; c.out_features }
                    _ => continue,
                };
                l.bias = Some((0..out).map(|i| 0.05 * (i as f32 - 2.0)).collect());
            }
        }
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let data = (0..n.input.len())
            .map(|_| if r.random_bool(density) { r.random_range(1..=3) } else { 0 })
            .collect();
        let fr = frame(n.input, data);
        let plain = engine(&chip, &n, &RunOptions::default());
        let off = engine(&chip, &n, &RunOptions {
            slow_clock_hz: Some(hz),
            congestion_balancer: Some(false),
            decimate: Some(0),
            ..RunOptions::default()
        });
        let a = plain.simulate(&fr, true).unwrap();
        let (b, _) = off.simulate_from(&fr, true, index, None).unwrap();
        proptest::prop_assert_eq!(&a.stats, &b.stats);
        proptest::prop_assert_eq!(&a.traces, &b.traces);
    }
}

/// The sinabs rule with leak: one neuron (weight 1: 127, threshold 127) with bias 0.25 (32)
/// and no input, 4 steps per 1 ms frame. Without leak sinabs adds the bias every step:
/// 32, 64, 96, 128 (fires, 1 left). With leak on a 2 kHz slow clock the bias comes on the
/// ticks instead: frame 0's tick at 500 us falls into step 2 (steps are the frame's
/// quarters), so the neuron holds 32 and never fires; the tick costs one leak update.
#[test]
fn sinabs_rule_takes_the_bias_on_the_slow_clock_when_leaking() {
    use neurochip::engine::DynapRule;
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(
        input,
        vec![lin("a", vec![], vec![vec![1.0]], Some(vec![0.25]))],
    );
    let sinabs = RunOptions {
        steps: 4,
        dynapcnn_rule: DynapRule::Sinabs,
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &sinabs);
    assert_eq!(quantised(&e, 0), (vec![127], vec![32], 127, -127));
    let silent = frame(input, vec![0]);
    let r = e.simulate(&silent, true).unwrap();
    assert_eq!(
        (r.traces[0].state.clone(), r.traces[0].spikes.clone()),
        (vec![1], vec![1])
    );
    let leaky = RunOptions {
        leak: Leak::All,
        slow_clock_hz: Some(2000.0),
        ..sinabs.clone()
    };
    let e = engine(&chip, &n, &leaky);
    assert_eq!(
        neurochip::neuron::dynapcnn::slow_clock_ticks(0, 1_000_000_000, 500_000_000, 4),
        vec![0, 0, 1, 0]
    );
    let (r, _) = e.simulate_from(&silent, true, 0, None).unwrap();
    assert_eq!(
        (r.traces[0].state.clone(), r.traces[0].spikes.clone()),
        (vec![32], vec![0])
    );
    let rep = e.run(&[silent.clone(), silent.clone()]).unwrap();
    let st = rep.state.as_ref().unwrap();
    assert_eq!(st.leak_layers, vec!["a".to_string()]);
    // Frame 0: the tick at 500 us; frame 1: those at 1000 and 1500 us.
    assert_eq!(st.leak_updates, 3);
    // 4 steps x 1 neuron per frame, plus the leak updates.
    assert_eq!(rep.neuron_updates, 2 * 4 + 3);
    // speck2f: leak 10 pJ per neuron and tick, neuron update 0 pJ, no spike.
    assert!((rep.energy.neuron_uj - 3.0 * 10.0 * 1e-6).abs() < 1e-12);
}

/// The sinabs rule with every layer leaking on a 10 kHz slow clock equals the dense
/// reference with the same ticks per step, state and spikes of every layer, wherever in
/// the stream the frame is placed (the ticks per step differ: 2, 2, 3, 2 in frame 0); and
/// the leak is not vacuous: without it the results differ.
#[test]
fn sinabs_leak_matches_the_dense_reference() {
    use neurochip::dense;
    use neurochip::engine::DynapRule;
    let chip = chip::load("speck2f").unwrap();
    let mut n = crate::nets::ball_dynapcnn(3);
    for (i, l) in n.layers.iter_mut().enumerate() {
        let out = match &mut l.op {
            neurochip::model::Op::Conv2d(cv) => {
                cv.bias = true;
                cv.out_channels
            }
            neurochip::model::Op::Linear(lin) => {
                lin.bias = true;
                lin.out_features
            }
            _ => continue,
        };
        l.bias = Some(
            (0..out)
                .map(|o| if (o + i) % 3 == 0 { -0.05 } else { 0.08 })
                .collect(),
        );
    }
    let opts = RunOptions {
        steps: 4,
        dynapcnn_rule: DynapRule::Sinabs,
        leak: Leak::All,
        slow_clock_hz: Some(10_000.0),
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &opts);
    let plain = engine(
        &chip,
        &n,
        &RunOptions {
            leak: Leak::Off,
            ..opts.clone()
        },
    );
    let leaking: Vec<bool> = e
        .hw()
        .layers
        .iter()
        .map(|l| l.bias.iter().any(|&b| b != 0))
        .collect();
    assert!(leaking.iter().all(|&b| b));
    let neurons: u64 = e.hw().layers.iter().map(|l| l.neurons() as u64).sum();
    let period = 100_000_000;
    assert_eq!(
        neurochip::neuron::dynapcnn::slow_clock_ticks(0, 1_000_000_000, period, 4),
        vec![2, 2, 3, 2]
    );
    let mut differs = false;
    for (index, seed) in [(0u64, 10u64), (1, 11), (7, 12)] {
        let f = crate::nets::random_frame(seed, 0.1);
        let ticks = neurochip::neuron::dynapcnn::slow_clock_ticks(
            index * 1_000_000_000,
            1_000_000_000,
            period,
            4,
        );
        let (got, _) = e.simulate_from(&f, true, index, None).unwrap();
        let want = dense::run_leak(
            e.hw(),
            &f,
            4,
            dense::Leak {
                layers: &leaking,
                ticks: &ticks,
            },
        )
        .unwrap();
        for (l, (g, w)) in got.traces.iter().zip(&want).enumerate() {
            assert_eq!(g.spikes, w.spikes, "frame {index} layer {l} spikes");
            assert_eq!(g.state, w.state, "frame {index} layer {l} state");
            assert_eq!(g.output, w.output, "frame {index} layer {l} output");
        }
        let leak_updates: u64 = got.stats.layers.iter().map(|l| l.counts.leak_updates).sum();
        assert_eq!(leak_updates, neurons * ticks.iter().sum::<u64>());
        let base = plain.simulate(&f, true).unwrap();
        differs |= base.traces != got.traces;
        assert!(
            want.last().unwrap().output.iter().any(|&x| x != 0),
            "frame {index}: no output activity"
        );
    }
    assert!(differs, "the leak changed nothing");
}

/// The chip rule's leak under per-step input (`--input-steps`): step t stands for the
/// real-time window `[t, t + 1) x 1 ms`, so the slow-clock ticks fall over all four
/// windows, not only the first. The layer of `bias_leaks_on_every_neuron_each_tick` with
/// two neurons (weights 127, 0; biases -32, 64; threshold 127, min_v -127), a 2 kHz clock
/// (ticks at 0.5, 1, 1.5, ... 3.5 ms: 7 in 4 ms) and input [1], [0], [0], [1]. By hand, each
/// window's ticks at its offsets from the step's start, a tick at the start before the
/// step's event:
/// step 0: event [127 fires -> 0, 0], tick at 0.5 ms [-32, 64];
/// step 1: tick [-64, 128 fires -> 1], tick [-96, 65];
/// step 2: tick [-128 -> -127, 129 fires -> 2], tick [-127, 66];
/// step 3: tick [-127, 130 fires -> 3], event [0, 3], tick [-32, 67].
/// Ticks only within the first 1 ms (the bug) would give one tick: [95, 64], spikes [1, 0].
#[test]
fn leak_ticks_fall_over_every_window_of_per_step_input() {
    use neurochip::engine::Stimulus;
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(
        input,
        vec![lin(
            "a",
            vec![],
            vec![vec![1.0], vec![0.0]],
            Some(vec![-0.25, 0.5]),
        )],
    );
    let opts = RunOptions {
        carry_state: true,
        leak: Leak::All,
        slow_clock_hz: Some(2000.0),
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &opts);
    assert_eq!(quantised(&e, 0), (vec![127, 0], vec![-32, 64], 127, -127));
    let steps: Vec<Frame> = [1, 0, 0, 1]
        .iter()
        .map(|&v| frame(input, vec![v]))
        .collect();
    let (r, _) = e
        .simulate_stream(Stimulus::Steps(&steps), true, &[], 0, None)
        .unwrap();
    assert_eq!(
        (r.traces[0].state.clone(), r.traces[0].spikes.clone()),
        (vec![-32, 67], vec![1, 3])
    );
    let rep = e.run_traced(&[Stimulus::Steps(&steps)], &[]).unwrap();
    let st = rep.state.as_ref().unwrap();
    // 7 ticks x 2 neurons; plus 2 synops per event.
    assert_eq!(st.leak_updates, 14);
    assert_eq!((rep.synops, rep.neuron_updates, rep.spikes), (4, 18, 4));
    assert_eq!(out_counts(&rep), vec![vec![1, 3]]);
    // speck2f: leak 10 pJ per neuron and tick, spike 10 pJ, neuron update 0 pJ.
    assert!((rep.energy.neuron_uj - (14.0 * 10.0 + 4.0 * 10.0) * 1e-6).abs() < 1e-12);
    // Timing (speck2f: event 373 ns + 1 ns a synop, spike 2 ns, leak 1 ns a neuron): step
    // 0 ends with its tick at 500.002 us; steps 1 and 2 each last 500 us + 4 ns (a tick
    // and its spike) + 2 ns; step 3 adds the event's 375 ns inside its 500 us: 2000.008 us.
    let lat = rep.inferences[0].latency_us;
    assert!((lat - 2000.008).abs() < 1e-9, "{lat}");
    // The four windows are 4 ms of input, processed in 2 ms: in real time.
    let rt = rep.realtime;
    assert_eq!((rt.frames, rt.late_frames), (1, 0));
    assert_eq!(rt.frame_period_us, 4000.0);
    assert!((rt.worst_ratio - 2000.008 / 4000.0).abs() < 1e-12);
}

/// The sinabs rule's leak under per-step input: each step takes the ticks of its own 1 ms
/// window ([1, 2, 2, 2] at 2 kHz over four windows), not a quarter of the first window's
/// ([0, 0, 1, 0]). One neuron (127, threshold 127) with bias 32 and silent input: 32, 96,
/// 160 (fires once, multi-spike: 33), 97.
#[test]
fn sinabs_leak_under_per_step_input_takes_each_windows_ticks() {
    use neurochip::engine::{DynapRule, Stimulus};
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(
        input,
        vec![lin("a", vec![], vec![vec![1.0]], Some(vec![0.25]))],
    );
    let opts = RunOptions {
        dynapcnn_rule: DynapRule::Sinabs,
        leak: Leak::All,
        slow_clock_hz: Some(2000.0),
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &opts);
    assert_eq!(quantised(&e, 0), (vec![127], vec![32], 127, -127));
    assert_eq!(
        neurochip::neuron::dynapcnn::slow_clock_ticks(0, 4_000_000_000, 500_000_000, 4),
        vec![1, 2, 2, 2]
    );
    let silent = vec![frame(input, vec![0]); 4];
    let (r, _) = e
        .simulate_stream(Stimulus::Steps(&silent), true, &[], 0, None)
        .unwrap();
    assert_eq!(
        (r.traces[0].state.clone(), r.traces[0].spikes.clone()),
        (vec![97], vec![1])
    );
    let leak: u64 = r.stats.layers.iter().map(|l| l.counts.leak_updates).sum();
    assert_eq!(leak, 7);
}

/// The sinabs rule with leak under per-step input equals the dense reference fed the same
/// frames with each step's ticks (10 kHz: 10 a window), on the ball network with biases.
#[test]
fn sinabs_leak_per_step_input_matches_the_dense_reference() {
    use neurochip::dense;
    use neurochip::engine::{DynapRule, Stimulus};
    let chip = chip::load("speck2f").unwrap();
    let mut n = crate::nets::ball_dynapcnn(3);
    for (i, l) in n.layers.iter_mut().enumerate() {
        let out = match &mut l.op {
            neurochip::model::Op::Conv2d(cv) => {
                cv.bias = true;
                cv.out_channels
            }
            neurochip::model::Op::Linear(lin) => {
                lin.bias = true;
                lin.out_features
            }
            _ => continue,
        };
        l.bias = Some(
            (0..out)
                .map(|o| if (o + i) % 3 == 0 { -0.05 } else { 0.08 })
                .collect(),
        );
    }
    let opts = RunOptions {
        dynapcnn_rule: DynapRule::Sinabs,
        leak: Leak::All,
        slow_clock_hz: Some(10_000.0),
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &opts);
    let leaking: Vec<bool> = e
        .hw()
        .layers
        .iter()
        .map(|l| l.bias.iter().any(|&b| b != 0))
        .collect();
    let frames: Vec<Frame> = (0..3)
        .map(|k| crate::nets::random_frame(20 + k, 0.1))
        .collect();
    let ticks = neurochip::neuron::dynapcnn::slow_clock_ticks(0, 3_000_000_000, 100_000_000, 3);
    // Ticks at 0.1, 0.2, ... ms: 9 in the first window (none at 0), then 10 each.
    assert_eq!(ticks, vec![9, 10, 10]);
    let (got, _) = e
        .simulate_stream(Stimulus::Steps(&frames), true, &[], 0, None)
        .unwrap();
    let want = dense::run_steps_leak(
        e.hw(),
        &frames,
        dense::Leak {
            layers: &leaking,
            ticks: &ticks,
        },
    )
    .unwrap();
    for (l, (g, w)) in got.traces.iter().zip(&want).enumerate() {
        assert_eq!(g.spikes, w.spikes, "layer {l} spikes");
        assert_eq!(g.state, w.state, "layer {l} state");
        assert_eq!(g.output, w.output, "layer {l} output");
    }
    assert!(want.last().unwrap().output.iter().any(|&x| x != 0));
    let neurons: u64 = e.hw().layers.iter().map(|l| l.neurons() as u64).sum();
    let leak: u64 = got.stats.layers.iter().map(|l| l.counts.leak_updates).sum();
    assert_eq!(leak, neurons * 29);
}

/// The real-time check by hand: one neuron (weight 127, threshold 212) and a frame period
/// of 0.5 us. Frame 0 has one event (373 ns + a 1 ns synop = 374 ns: in time, 0.748 of the
/// period); frame 1 two (374 ns, then 374 ns + the spike's 2 ns: 750 ns, 1.5 periods: late).
#[test]
fn realtime_counts_frames_processed_slower_than_their_period() {
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(input, vec![lin("a", vec![], vec![vec![0.6]], None)]);
    let opts = RunOptions {
        frame_us: 0.5,
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &opts);
    assert_eq!(quantised(&e, 0), (vec![127], vec![0], 212, -212));
    let r = e
        .run(&[frame(input, vec![1]), frame(input, vec![2])])
        .unwrap();
    let lat: Vec<f64> = r.inferences.iter().map(|i| i.latency_us).collect();
    assert!(
        (lat[0] - 0.374).abs() < 1e-12 && (lat[1] - 0.750).abs() < 1e-12,
        "{lat:?}"
    );
    let rt = r.realtime;
    assert_eq!(rt.frame_period_us, 0.5);
    assert_eq!((rt.frames, rt.late_frames, rt.worst_index), (2, 1, Some(1)));
    assert!((rt.worst_ratio - 1.5).abs() < 1e-12, "{}", rt.worst_ratio);
    let w = rt.warning().unwrap();
    assert!(
        w.contains("1 of 2 inference(s) took longer than the 0.5 us frame period")
            && w.contains("worst 1.50x the period, inference 1"),
        "{w}"
    );
    // Frame 0 alone is in time: no warning.
    let r = e.run(&[frame(input, vec![1])]).unwrap();
    assert_eq!((r.realtime.late_frames, r.realtime.warning()), (0, None));
    let v = serde_json::to_value(&r).unwrap();
    assert_eq!(v["realtime"]["late_frames"], 0);
    assert_eq!(v["realtime"]["frames"], 1);
}

/// Several per-step inferences pushed into one carried stream: each starts where the real
/// time of the one before ends (a 4-step inference covers 4 ms), not at its index x 1 ms.
/// One neuron (weight 127, bias 64, threshold 127), an 800 Hz slow clock (ticks at 1.25,
/// 2.5, 3.75, 5 ms, ...). Inference A: 4 silent steps over [0, 4) ms; B: one step [1] over
/// [4, 5) ms; C: one silent step over [5, 6) ms. By hand (a tick at a window's start before
/// the step's event):
/// A: ticks at 1.25 (step 1, +0.25 ms), 2.5 (step 2, +0.5), 3.75 (step 3, +0.75): 64,
///    128 fires -> 1, 65; one spike.
/// B: no tick in [4, 5); the event: 192 fires -> 65.
/// C: the tick at 5 ms, the window's start: 129 fires -> 2.
/// Placed at index x 1 ms (the bug) B would cover [1, 2) (the tick at 1.25 ms: two spikes)
/// and C [2, 3) (the tick at 2.5 ms: none).
#[test]
fn per_step_inferences_of_a_stream_follow_each_other_in_real_time() {
    use neurochip::engine::Stimulus;
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(
        input,
        vec![lin("a", vec![], vec![vec![1.0]], Some(vec![0.5]))],
    );
    let opts = RunOptions {
        carry_state: true,
        leak: Leak::All,
        slow_clock_hz: Some(800.0),
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &opts);
    assert_eq!(quantised(&e, 0), (vec![127], vec![64], 127, -127));
    let a = vec![frame(input, vec![0]); 4];
    let b = vec![frame(input, vec![1])];
    let c = vec![frame(input, vec![0])];
    let stimuli = [
        Stimulus::Steps(&a),
        Stimulus::Steps(&b),
        Stimulus::Steps(&c),
    ];
    let all: Vec<bool> = vec![true];
    let rep = e.run_traced(&stimuli, &all).unwrap();
    assert_eq!(out_counts(&rep), vec![vec![1], vec![1], vec![1]]);
    let v: Vec<Vec<i64>> = rep
        .inferences
        .iter()
        .map(|i| i.layers[0].trace.as_ref().unwrap().v.clone())
        .collect();
    assert_eq!(v, vec![vec![0, 64, 1, 65], vec![65], vec![2]]);
    assert_eq!(rep.state.as_ref().unwrap().leak_updates, 4);
    // Timing (speck2f: event 373 ns + 1 ns a synop, spike 2 ns, leak 1 ns a neuron): A's
    // step 0 is empty; step 1's tick at 250 us (1 ns); step 2's at 250.001 + 500 us (1 ns
    // and its spike's 2 ns); step 3's at 750.004 + 750 us: 1500.005 us. B: the event and its
    // spike, 376 ns. C: the tick and its spike, 3 ns.
    let lat: Vec<f64> = rep.inferences.iter().map(|i| i.latency_us).collect();
    let want = [1500.005, 0.376, 0.003];
    for (l, w) in lat.iter().zip(want) {
        assert!((l - w).abs() < 1e-9, "{lat:?}");
    }
    // The stream's clock lives in the stream: the same inferences pushed in two batches
    // give the same report.
    let mut s = e.stream(&all);
    let mut infs = s.push(&stimuli[..1]).unwrap();
    infs.extend(s.push(&stimuli[1..]).unwrap());
    let two = s.finish(infs);
    assert_eq!(
        serde_json::to_value(&two).unwrap(),
        serde_json::to_value(&rep).unwrap()
    );
    // Reset per frame (independent inferences from rest), the ticks still fall where the
    // stream's clock puts them: A as above; B from rest: 127 fires -> 0; C from rest: the
    // tick at 5 ms, 64. At index x 1 ms, B would take the 1.25 ms tick as well: 5 leak
    // updates, not 4.
    let once = RunOptions {
        carry_state: false,
        ..opts.clone()
    };
    let rep = engine(&chip, &n, &once).run_traced(&stimuli, &[]).unwrap();
    assert_eq!(out_counts(&rep), vec![vec![1], vec![1], vec![0]]);
    assert_eq!(rep.state.as_ref().unwrap().leak_updates, 4);
}

/// A frame repeated over `steps` N > 1 with the leak on: the N steps divide the frame's
/// 1 ms in equal slices (as the sinabs rule's ticks do) and each step takes the ticks of
/// its own slice, at their offsets from the step's start. One neuron (weight 127, bias -32,
/// threshold 127, min_v -127), a 4 kHz clock (ticks at 0.25, 0.5, 0.75 ms in the frame),
/// 4 steps of the frame [1]: slices of 250 us, the ticks at the start of steps 1, 2 and 3.
/// By hand (the tick before the step's event):
/// step 0: 127 fires -> 0; step 1: tick -32, event 95; step 2: tick 63, event 190 fires
/// -> 63; step 3: tick 31, event 158 fires -> 31.
/// Before the fix all three ticks were queued at 250, 500 and 750 us into step 0, which
/// then lasted 750 us (states -96, 31, 31, 31 after the steps, and 751 us of latency).
#[test]
fn leak_ticks_of_a_repeated_frame_fall_in_their_steps_slices() {
    let chip = chip::load("speck2f").unwrap();
    let input = Shape::new(1, 1, 1);
    let n = net(
        input,
        vec![lin("a", vec![], vec![vec![1.0]], Some(vec![-0.25]))],
    );
    let opts = RunOptions {
        steps: 4,
        carry_state: true,
        leak: Leak::All,
        slow_clock_hz: Some(4000.0),
        ..RunOptions::default()
    };
    let e = engine(&chip, &n, &opts);
    assert_eq!(quantised(&e, 0), (vec![127], vec![-32], 127, -127));
    // The sinabs rule's count of ticks per step, the same slices.
    assert_eq!(
        neurochip::neuron::dynapcnn::slow_clock_ticks(0, 1_000_000_000, 250_000_000, 4),
        vec![0, 1, 1, 1]
    );
    let f = frame(input, vec![1]);
    let rep = e
        .run_traced(&[neurochip::engine::Stimulus::Repeat(&f)], &[true])
        .unwrap();
    let tr = rep.inferences[0].layers[0].trace.as_ref().unwrap();
    assert_eq!(tr.v, vec![0, 95, 63, 31]);
    assert_eq!(tr.spikes, vec![1, 0, 1, 1]);
    assert_eq!(rep.state.as_ref().unwrap().leak_updates, 3);
    // Timing: step 0 the event and its spike (376 ns); step 1 the tick (1 ns) and the event
    // (374 ns); steps 2 and 3 the tick, the event and its spike (377 ns each): 1.505 us.
    let lat = rep.inferences[0].latency_us;
    assert!((lat - 1.505).abs() < 1e-9, "{lat}");
    // The second frame of the stream covers [1, 2) ms: ticks at 1 (step 0's start), 1.25,
    // 1.5 and 1.75 ms, one a step. From 31: step 0: tick -1, event 126; step 1: tick 94,
    // event 221 fires -> 94; step 2: tick 62, event 189 fires -> 62; step 3: 30, 157 fires
    // -> 30.
    let rep = e.run(&[f.clone(), f.clone()]).unwrap();
    assert_eq!(out_counts(&rep), vec![vec![3], vec![3]]);
    assert_eq!(rep.state.as_ref().unwrap().leak_updates, 7);
}
