//! Closed-loop tracking: the ROI follows the detector's own answers.

use neurochip::engine::{DynapRule, Engine, InitState, Layout, RunOptions};
use neurochip::model::Shape;
use neurochip::trace::truth::GroundTruth;
use neurochip::trace::writer::Evt3Writer;
use neurochip::trace::{Event, Geometry, OpenOptions, Reader};

use super::common::{neurochip, tempdir};
use super::nets::{layer, linear, msif, network};

/// A detector that is exact up to a known offset: x neuron `i` sums column `i` of the frame
/// and y neuron `j` row `j`, so for a 3 x 3 blob the first maximum is the blob's left column
/// and top row, one pixel left of and above its centre pixel.
fn column_row_detector() -> neurochip::model::Network {
    column_row_detector_w(1.0)
}

/// [`column_row_detector`] with every weight `w` (threshold 1).
fn column_row_detector_w(w_px: f32) -> neurochip::model::Network {
    let layers = vec![layer("xy", linear(128), msif(1.0))];
    let mut net = network("xy", Shape::new(1, 64, 64), layers, 0, |_, _| 0.0);
    let w = &mut net.layers[0].weight.as_mut().unwrap().data;
    for p in 0..64 * 64 {
        let (y, x) = (p / 64, p % 64);
        w[x * 4096 + p] = w_px;
        w[(64 + y) * 4096 + p] = w_px;
    }
    net
}

/// A 3 x 3 blob centred on pixel `(cx(t), cy)` for every 100 us of each millisecond in
/// `flights` (`(first ms, last ms, x at the first ms, px per ms, row)`), with its ground
/// truth at the centre pixel's centre.
fn blob_recording(
    dir: &std::path::Path,
    flights: &[(u64, u64, u64, u64, u16)],
    label_every_ms: u64,
) -> (std::path::PathBuf, GroundTruth) {
    let g = Geometry {
        width: 320,
        height: 240,
    };
    let path = dir.join("blob.raw");
    let mut w = Evt3Writer::new(std::fs::File::create(&path).unwrap(), g).unwrap();
    let mut csv = String::from("t_us,x_px,y_px,radius_px,visible,flight\n");
    let last = flights.iter().map(|f| f.1).max().unwrap();
    for ms in 0..=last + 1 {
        let on = flights
            .iter()
            .enumerate()
            .find(|(_, f)| (f.0..=f.1).contains(&ms));
        match on {
            Some((id, &(first, _, x0, v, y))) => {
                let cx = (x0 + v * (ms - first)) as u16;
                for k in 0..10 {
                    for dy in 0..3 {
                        for dx in 0..3 {
                            w.push(&Event {
                                t_us: ms * 1000 + k * 100,
                                x: cx - 1 + dx,
                                y: y - 1 + dy,
                                p: 1,
                            })
                            .unwrap();
                        }
                    }
                }
                if ms % label_every_ms == 0 {
                    csv += &format!("{},{}.5,{}.5,1.5,1,{id}\n", ms * 1000 + 500, cx, y);
                }
            }
            None => {
                // A noise event keeps time moving between flights.
                w.push(&Event {
                    t_us: ms * 1000,
                    x: 5,
                    y: 5,
                    p: 0,
                })
                .unwrap();
                csv += &format!("{},0,0,0,0,-1\n", ms * 1000 + 500);
            }
        }
    }
    w.finish().unwrap();
    let gt = dir.join("blob_gt.csv");
    std::fs::write(&gt, csv).unwrap();
    (path, GroundTruth::load(&gt).unwrap())
}

#[test]
fn the_roi_follows_the_detector_through_each_flight() {
    let d = tempdir("track");
    // Flight 0: 30 ms rightwards at 2 px/ms; a gap; flight 1 elsewhere, 20 ms standing still.
    let flights = [(2, 31, 60, 2, 100), (40, 59, 250, 0, 60)];
    let (rec, truth) = blob_recording(&d, &flights, 1);
    let chip = neurochip::chip::load("speck2f").unwrap();
    let net = column_row_detector();
    let layout = Layout::sequential(&chip, &net).unwrap();
    for rule in [DynapRule::Chip, DynapRule::Sinabs] {
        let opts = RunOptions {
            dynapcnn_rule: rule,
            ..RunOptions::default()
        };
        let eng = Engine::new(&chip, &net, &layout, &opts).unwrap();
        let mut r = Reader::open(&rec, &OpenOptions::default()).unwrap();
        let t = neurochip::track::track(&mut r, &eng, &truth, 10_000).unwrap();
        // Each flight's first frame only places the ROI; every later frame is answered.
        assert_eq!(t.starts, 2, "{rule:?}");
        assert_eq!(t.frames, 29 + 19, "{rule:?}");
        assert_eq!((t.silent_frames, t.lost_frames), (0, 0));
        // The answer is one pixel left and up of the centre, on every frame: the ROI kept
        // the blob in view all the way (it moved 58 px in flight 0, far beyond one ROI).
        for f in t.track.iter().filter(|f| f.estimate.is_some()) {
            let e = f.error_px.unwrap();
            assert!(
                (e - 2f64.sqrt()).abs() < 1e-9,
                "{rule:?} at {} us: {e}",
                f.t_us
            );
        }
        assert_eq!(t.flights.len(), 2);
        assert_eq!(t.flights[0].frames, 29);
        assert!(t.mean_latency_us.unwrap() > 0.0);
    }
    // Labels every 5 ms only: a trajectory starts on its first label (ms 5 and ms 40) and
    // runs on between labels, scored only where one exists.
    let (rec, truth) = blob_recording(&d, &flights, 5);
    let eng = Engine::new(&chip, &net, &layout, &RunOptions::default()).unwrap();
    let mut r = Reader::open(&rec, &OpenOptions::default()).unwrap();
    let t = neurochip::track::track(&mut r, &eng, &truth, 10_000).unwrap();
    assert_eq!(t.starts, 2);
    assert_eq!(t.frames, 26 + 19);
    assert_eq!(t.scored_frames, 5 + 3);
    assert_eq!(t.lost_frames, 0);
    assert!((t.mean_error_px.unwrap() - 2f64.sqrt()).abs() < 1e-9);
}

#[test]
fn track_cli_runs_the_shipped_detectors() {
    let r = neurochip(&["track", "--frames", "300", "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let j: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let tracks = j["tracks"].as_array().unwrap();
    assert_eq!(tracks.len(), 3);
    let speck = &tracks[0];
    assert_eq!(speck["chip"], "speck2f");
    assert!(speck["frames"].as_u64().unwrap() > 100, "{speck}");
    assert!(speck["mean_error_px"].as_f64().is_some());
    assert_eq!(speck["frames"], 300);
    assert_eq!(
        speck["track"].as_array().unwrap().len(),
        300 + speck["starts"].as_u64().unwrap() as usize
    );
    let st = &speck["state"];
    assert_eq!(st["reset_per_frame"], false, "{st}");
    assert!(st["idle_windows"].as_u64().unwrap() > 0, "{st}");
    // Akida and Loihi 2 frames are independent inferences: no state object.
    assert!(tracks[1]["state"].is_null());
    // The default step count is the paper's protocol (Table I), as in `table`: the chip
    // rule's 8 presentations on Speck, Akida 1, Loihi 2 20.
    let steps: Vec<_> = tracks.iter().map(|t| t["steps"].as_u64()).collect();
    assert_eq!(steps, vec![Some(8), Some(1), Some(20)]);
    // The sinabs rule's protocol is 1 step; an explicit --steps wins over the default.
    for (args, want) in [
        (&["--dynapcnn-rule", "sinabs"][..], 1),
        (&["--steps", "3"][..], 3),
    ] {
        let mut a = vec![
            "track",
            "--frames",
            "5",
            "--chip",
            "speck2f",
            "--model",
            "models/ball-dynapcnn-trained.toml",
            "--json",
        ];
        a.extend_from_slice(args);
        let r = neurochip(&a);
        assert_eq!(r.code, 0, "{}", r.stderr);
        let j: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        assert_eq!(j["tracks"][0]["steps"], want, "{args:?}");
    }
    let r = neurochip(&[
        "track",
        "--frames",
        "50",
        "--chip",
        "speck2f",
        "--model",
        "models/ball-dynapcnn-trained.toml",
        "--reset-per-frame",
        "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let j: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(j["tracks"][0]["state"]["reset_per_frame"], true);
    assert_eq!(j["tracks"][0]["state"]["idle_windows"], 0);
    let r = neurochip(&["track", "--gt", "no/such.csv"]);
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains("no/such.csv"), "{}", r.stderr);
}

/// `--chip` alone tracks with that chip family's shipped trained detector, as `run` does:
/// the same report as naming the model (the model key included), on each family.
#[test]
fn track_chip_alone_takes_its_trained_model() {
    for (chip, model) in [
        ("speck2f", "models/ball-dynapcnn-trained.toml"),
        ("akd1000", "models/ball-akida-trained.toml"),
    ] {
        let alone = neurochip(&["track", "--frames", "4", "--chip", chip, "--json"]);
        assert_eq!(alone.code, 0, "{chip}: {}", alone.stderr);
        let named = neurochip(&[
            "track", "--frames", "4", "--chip", chip, "--model", model, "--json",
        ]);
        assert_eq!(named.code, 0, "{chip}: {}", named.stderr);
        assert_eq!(alone.stdout, named.stdout, "{chip}");
        let j: serde_json::Value = serde_json::from_str(&alone.stdout).unwrap();
        assert_eq!(j["tracks"].as_array().unwrap().len(), 1);
        assert_eq!(j["tracks"][0]["chip"], chip);
    }
    // A model still needs its chip.
    let r = neurochip(&["track", "--model", "models/ball-akida-trained.toml"]);
    assert_eq!(r.code, 2, "{}", r.stderr);
}

/// Weights of 0.3 (127 of a threshold of 423): one frame's blob gives each of its three
/// columns' and rows' neurons 3 x 127 = 381, below threshold. Carried from frame to frame,
/// frame k (from 1) fires where floor(381 k / 423) grows, that is on every frame but the
/// 1st, 11th, 21st and 31st (one spike at most: 381 + a residue < 423 stays below 2 x 423);
/// reset per frame, no frame ever fires. Both flights stand on the same spot with their
/// truth on the blob's top-left pixel, where the answer falls, so the ROI never moves and
/// the same neurons integrate through the 8 idle windows between the flights: flight 1
/// goes on with flight 0's residue (51) and answers at once.
#[test]
fn track_carries_state_between_frames_and_flights() {
    let d = tempdir("track-carry");
    let flights = [(2, 31, 100, 0, 100), (40, 49, 100, 0, 100)];
    let (rec, _) = blob_recording(&d, &flights, 1);
    // Move the truth onto the blob's top-left pixel (one pixel left and up).
    let gt = d.join("blob_gt.csv");
    let csv: String = std::fs::read_to_string(&gt)
        .unwrap()
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            match f[4] {
                "1" => {
                    let m = |s: &str| s.parse::<f64>().unwrap() - 1.0;
                    format!(
                        "{},{},{},{},{},{}\n",
                        f[0],
                        m(f[1]),
                        m(f[2]),
                        f[3],
                        f[4],
                        f[5]
                    )
                }
                _ => format!("{l}\n"),
            }
        })
        .collect();
    std::fs::write(&gt, csv).unwrap();
    let truth = GroundTruth::load(&gt).unwrap();
    let chip = neurochip::chip::load("speck2f").unwrap();
    let net = column_row_detector_w(0.3);
    let layout = Layout::sequential(&chip, &net).unwrap();
    let run = |carry_state: bool| {
        let opts = RunOptions {
            carry_state,
            ..RunOptions::default()
        };
        let eng = Engine::new(&chip, &net, &layout, &opts).unwrap();
        let hw = &eng.hw().layers[0];
        assert_eq!(hw.weight.iter().max(), Some(&127));
        let neurochip::neuron::HwNeuron::If(p) = hw.neuron else {
            panic!("not IF")
        };
        assert_eq!(p.threshold, 423);
        let mut r = Reader::open(&rec, &OpenOptions::default()).unwrap();
        neurochip::track::track(&mut r, &eng, &truth, 10_000).unwrap()
    };
    let silent = |t: &neurochip::track::Track| -> Vec<usize> {
        t.track
            .iter()
            .filter(|f| f.latency_us.is_some())
            .enumerate()
            .filter(|(_, f)| f.silent)
            .map(|(k, _)| k + 1)
            .collect()
    };
    let carried = run(true);
    assert_eq!(carried.frames, 29 + 9);
    assert_eq!(silent(&carried), vec![1, 11, 21, 31]);
    let st = carried.state.unwrap();
    assert!(!st.reset_per_frame);
    assert_eq!(st.init_state, InitState::Zero);
    // Idle windows: flight 0's start, the 8 between the flights, flight 1's start, and the
    // recording's last window (ms 50, out of view).
    assert_eq!(st.idle_windows, 1 + 8 + 1 + 1);
    // Every answer lands on the truth.
    assert_eq!(carried.mean_error_px, Some(0.0));
    assert_eq!(carried.flights[1].frames, 9);

    let reset = run(false);
    assert_eq!(reset.frames, 29 + 9);
    assert_eq!(reset.silent_frames, 29 + 9);
    let st = reset.state.unwrap();
    assert!(st.reset_per_frame);
    assert_eq!(st.idle_windows, 0);
}
