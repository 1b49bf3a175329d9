//! `neurochip run` and `compare` through the real binary: JSON contract, exit codes,
//! determinism across thread counts, inputs from .npy and recordings.

use crate::common::{neurochip, npy_u8, tempdir};
use serde_json::Value;

fn json(args: &[&str]) -> Value {
    let r = neurochip(args);
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    serde_json::from_str(&r.stdout).unwrap_or_else(|e| panic!("bad JSON ({e}): {}", r.stdout))
}

#[test]
fn run_json_has_the_contract_keys() {
    for (chip, model) in [
        ("speck2f", "models/ball-dynapcnn.toml"),
        ("akd1000", "models/ball-akida.toml"),
        ("loihi2", "models/ball-loihi2.toml"),
    ] {
        let v = json(&[
            "run",
            "--chip",
            chip,
            "--model",
            model,
            "--frames",
            "2",
            "--json",
            "--per-inference",
        ]);
        for k in [
            "latency_us",
            "synops",
            "spikes",
            "neuron_updates",
            "energy_uj",
            "power_mw",
            "output",
            "seed",
            "version",
            "chip",
            "model",
            "inferences",
            "layers",
            "cores",
            "placement",
            "detection",
        ] {
            assert!(v.get(k).is_some(), "{chip}: key {k} missing");
        }
        assert!(v["latency_us"].as_f64().unwrap() > 0.0);
        assert_eq!(v["inferences"].as_array().unwrap().len(), 2);
        assert_eq!(v["chip"]["name"], chip);
        let e = &v["energy"];
        let sum: f64 = ["synapse_uj", "neuron_uj", "network_uj", "static_uj"]
            .iter()
            .map(|k| e[k].as_f64().unwrap())
            .sum();
        assert!((sum - v["energy_uj"].as_f64().unwrap()).abs() < 1e-9 * sum.max(1.0));
    }
}

#[test]
fn run_is_byte_identical_across_thread_counts() {
    let a = neurochip(&["run", "--frames", "6", "--json", "--threads", "1"]);
    let b = neurochip(&["run", "--frames", "6", "--json", "--threads", "3"]);
    assert_eq!(a.code, 0, "{}", a.stderr);
    assert_eq!(a.stdout, b.stdout);
}

#[test]
fn run_rejected_network_exits_1() {
    let r = neurochip(&[
        "run",
        "--chip",
        "speck2f",
        "--model",
        "models/ball-loihi2.toml",
    ]);
    assert_eq!(r.code, 1, "{}", r.stderr);
    assert!(r.stdout.contains("kernel_memory"));
}

#[test]
fn run_reads_npy_frames_and_rejects_bad_ones() {
    let d = tempdir("npy-frames");
    let mut px = vec![0u8; 2 * 64 * 64];
    for i in (0..px.len()).step_by(37) {
        px[i] = 1;
    }
    std::fs::write(d.join("f.npy"), npy_u8(&[2, 64, 64], &px)).unwrap();
    let v = json(&[
        "run",
        "--input",
        d.join("f.npy").to_str().unwrap(),
        "--json",
        "--per-inference",
    ]);
    assert_eq!(v["inferences"].as_array().unwrap().len(), 2);
    assert!(v["synops"].as_u64().unwrap() > 0);
    std::fs::write(d.join("bad.npy"), npy_u8(&[32, 32], &[1; 1024])).unwrap();
    let r = neurochip(&["run", "--input", d.join("bad.npy").to_str().unwrap()]);
    assert_eq!(r.code, 2);
    assert!(
        r.stderr.contains("bad.npy") && r.stderr.contains("32x32"),
        "{}",
        r.stderr
    );
    let full = npy_u8(&[64, 64], &[1; 4096]);
    std::fs::write(d.join("cut.npy"), &full[..full.len() - 100]).unwrap();
    let r = neurochip(&["run", "--input", d.join("cut.npy").to_str().unwrap()]);
    assert_eq!(r.code, 2, "{}", r.stdout);
    assert!(r.stderr.contains("cut.npy"), "{}", r.stderr);
}

#[test]
fn dynapcnn_rule_selects_the_engine_mode() {
    // The chip rule fires on transient potentials that the time-stepped sinabs rule would
    // let later inputs cancel, so neither rule bounds the other's spike count; the mode and
    // the synaptic work on the first layer (driven only by the input) must agree.
    let chip = json(&["run", "--frames", "4", "--json", "--dynapcnn-rule", "chip"]);
    let sinabs = json(&[
        "run",
        "--frames",
        "4",
        "--json",
        "--dynapcnn-rule",
        "sinabs",
    ]);
    assert_eq!(chip["mode"], "asynchronous_chip_rule");
    assert_eq!(sinabs["mode"], "asynchronous_sinabs_rule");
    assert_eq!(
        chip["layers"][0]["counts"]["synops"],
        sinabs["layers"][0]["counts"]["synops"]
    );
}

#[test]
fn compare_shows_all_three_chips_with_paper_values() {
    let v = json(&["compare", "--frames", "2", "--json"]);
    let rows = v.as_array().unwrap();
    assert_eq!(rows.len(), 3);
    for r in rows {
        assert_eq!(r["ok"], true);
        let t = r["inference_ms"].as_f64().unwrap();
        assert!(
            (r["time_ratio"].as_f64().unwrap() - t / r["paper_inference_ms"].as_f64().unwrap())
                .abs()
                < 1e-12
        );
    }
    // The paper's step counts: DynapCNN on the chip 8, Akida 1, Loihi 2 20.
    let steps: Vec<u64> = rows.iter().map(|r| r["steps"].as_u64().unwrap()).collect();
    assert_eq!(steps, vec![8, 1, 20]);
    // Each chip runs the detector trained for it, and says how well it detects.
    for r in rows {
        let file = r["model_file"].as_str().unwrap();
        assert!(file.ends_with("-trained.toml"), "{r}");
        assert!(r["error_px"].as_f64().is_some_and(|e| e.is_finite()), "{r}");
    }
    // The rule and state treatment of each row: the chip's rule everywhere; DynapCNN
    // carries its state by default, the others start every inference at rest.
    let rs = |rows: &[serde_json::Value]| -> Vec<(String, String)> {
        rows.iter()
            .map(|r| {
                (
                    r["rule"].as_str().unwrap().into(),
                    r["state"].as_str().unwrap().into(),
                )
            })
            .collect()
    };
    let want = |a: &str, b: &str| {
        vec![
            (a.into(), b.into()),
            ("chip".into(), "reset".into()),
            ("chip".into(), "reset".into()),
        ]
    };
    assert_eq!(rs(rows), want("chip", "carried"));
    // --dynapcnn-rule sinabs --reset-per-frame changes the DynapCNN row alone (at sinabs's
    // one step), and the row says so.
    let v = json(&[
        "compare",
        "--frames",
        "2",
        "--json",
        "--dynapcnn-rule",
        "sinabs",
        "--reset-per-frame",
    ]);
    let other = v.as_array().unwrap();
    assert_eq!(rs(other), want("sinabs", "reset"));
    let steps: Vec<u64> = other.iter().map(|r| r["steps"].as_u64().unwrap()).collect();
    assert_eq!(steps, vec![1, 1, 20]);
    assert_eq!(other[1], rows[1]);
    assert_ne!(other[0]["inference_ms"], rows[0]["inference_ms"]);
    let text = neurochip(&["compare", "--frames", "2", "--reset-per-frame"]);
    assert_eq!(text.code, 0, "{}", text.stderr);
    let speck = text
        .stdout
        .lines()
        .find(|l| l.starts_with("speck2f"))
        .unwrap();
    let cols: Vec<&str> = speck.split_whitespace().collect();
    assert_eq!(&cols[..4], &["speck2f", "chip", "reset", "8"], "{speck}");
}

#[test]
fn table_renders_the_paper_rows_in_every_format() {
    let r = neurochip(&["table", "--frames", "20", "--format", "json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let rows = v["rows"].as_array().unwrap();
    // DynapCNN four times (sinabs's rule and the chip's, each with state reset per frame
    // and carried), Akida and Loihi 2 once; each at the paper's step count.
    let keys: Vec<(String, String, String, u64)> = rows
        .iter()
        .map(|r| {
            (
                r["chip"].as_str().unwrap().into(),
                r["rule"].as_str().unwrap().into(),
                r["state"].as_str().unwrap().into(),
                r["steps"].as_u64().unwrap(),
            )
        })
        .collect();
    let want = [
        ("speck2f", "sinabs", "reset", 1),
        ("speck2f", "sinabs", "carried", 1),
        ("speck2f", "chip", "reset", 8),
        ("speck2f", "chip", "carried", 8),
        ("akd1000", "chip", "reset", 1),
        ("loihi2", "chip", "reset", 20),
    ];
    assert_eq!(
        keys,
        want.map(|(a, b, c, d)| (a.to_string(), b.to_string(), c.to_string(), d))
    );
    assert_eq!(rows[3]["paper_error_px"], 1.59);
    assert_eq!(rows[0]["paper_error_px"], 1.55);
    assert_eq!(rows[3]["inference_ms"]["n"], 20);
    assert!(rows[3]["error_px"]["mean"].as_f64().unwrap() > 0.0);
    let csv = neurochip(&["table", "--frames", "20", "--format", "csv"]).stdout;
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 7, "{csv}");
    assert!(lines.iter().all(|l| l.split(',').count() == 18), "{csv}");
    // Numbers only: the speck2f chip-rule row's error and its deviation parse.
    let cols: Vec<&str> = lines[4].split(',').collect();
    assert!(
        cols[6].parse::<f64>().is_ok() && cols[7].parse::<f64>().is_ok(),
        "{csv}"
    );
    // LaTeX: special characters of the input's path are escaped in the caption.
    let d = tempdir("table % & #");
    let root = crate::common::root();
    std::fs::copy(root.join("traces/rally.raw"), d.join("r_1.raw")).unwrap();
    std::fs::copy(root.join("traces/rally_gt.csv"), d.join("r_1_gt.csv")).unwrap();
    let (rec, gt) = (d.join("r_1.raw"), d.join("r_1_gt.csv"));
    let mut args = vec!["table", "--frames", "20", "--format", "latex", "--input"];
    args.extend([rec.to_str().unwrap(), "--gt", gt.to_str().unwrap()]);
    let tex = neurochip(&args).stdout;
    assert!(
        tex.contains(r"\begin{tabular}{llllrrrrrrrr}") && tex.contains("ball-dynapcnn-trained"),
        "{tex}"
    );
    assert!(
        tex.contains(r"table \% \& \#") && tex.contains(r"r\_1.raw"),
        "{tex}"
    );
    assert!(tex.contains(r"$\pm$"), "{tex}");
    let md = neurochip(&["table", "--frames", "20"]).stdout;
    assert_eq!(
        md.lines().filter(|l| l.starts_with("| speck2f")).count(),
        4,
        "{md}"
    );
}

/// Without `--model`, `run` takes the chip family's trained ball detector, so that `run
/// --chip loihi2` or `--chip akd1000` runs the paper's network for that chip instead of
/// being refused the DynapCNN one.
#[test]
fn run_without_model_takes_the_chip_familys_trained_detector() {
    for (chip, model, file) in [
        (
            "akd1000",
            "ball-akida-trained",
            "models/ball-akida-trained.toml",
        ),
        (
            "loihi2",
            "ball-loihi2-trained",
            "models/ball-loihi2-trained.toml",
        ),
        (
            "speck2f",
            "ball-dynapcnn-trained",
            "models/ball-dynapcnn-trained.toml",
        ),
    ] {
        let r = neurochip(&["run", "--chip", chip, "--frames", "2", "--json"]);
        assert_eq!(r.code, 0, "{chip}: {}", r.stderr);
        let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        assert_eq!(v["model"], model, "{chip}");
        let explicit = neurochip(&[
            "run", "--chip", chip, "--model", file, "--frames", "2", "--json",
        ]);
        assert_eq!(r.stdout, explicit.stdout, "{chip}");
    }
}
