//! NIR time constants in seconds: `--dt` and the exporters' conventions (fixtures from
//! `tests/data/nir/make_tau_fixtures.py`, written with the `nir` package).

use std::path::{Path, PathBuf};

use neurochip::model::{load_dt, load_nir, load_nir_dt, ModelError, Neuron};

use crate::common::neurochip;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/nir")
        .join(name)
}

/// The neurons of `lif1` and `cuba2` after loading `name` at `dt`.
fn neurons(name: &str, dt: Option<f64>) -> [Neuron; 2] {
    let net = load_nir_dt(&fixture(name), dt).unwrap_or_else(|e| panic!("{name} at {dt:?}: {e}"));
    let at = |l: &str| net.layers[net.index_of(l).unwrap()].neuron.clone();
    [at("fc1"), at("fc2")]
}

fn lif(du: u32, dv: u32, vth: i64) -> Neuron {
    Neuron::Lif {
        du,
        dv,
        vth,
        bias_mant: 0,
        bias_exp: 0,
    }
}

fn nir_error(r: Result<neurochip::model::Network, ModelError>) -> String {
    match r {
        Err(e @ ModelError::Nir { .. }) => e.to_string(),
        other => panic!("expected a NIR error, got {other:?}"),
    }
}

#[test]
fn snntorch_convention_at_two_time_steps() {
    // snnTorch writes tau = 1e-4 / (1 - beta) = 1 ms (beta 0.9), r = tau / 1e-4, and for
    // Synaptic tau_syn = 0.5 ms (alpha 0.8), w_in = tau_syn / 1e-4.
    // dt = 1e-4: tau = 10 steps -> dv = round(4096 / 10) = 410; gain r / 10 = 1 -> vth 256;
    // tau_syn = 5 steps -> du = round(4096 / 5) - 1 = 818, gain (10 / 10) (5 / 5) = 1.
    assert_eq!(
        neurons("lif_snntorch.nir", Some(1e-4)),
        [lif(4095, 410, 256), lif(818, 410, 256)]
    );
    // dt = 5e-5: 20 steps -> dv 205, gain 10 / 20 = 0.5 -> vth 512; tau_syn 10 steps ->
    // du = round(409.6) - 1 = 409, gain (10 / 20) (5 / 10) = 0.25 -> vth 1024.
    assert_eq!(
        neurons("lif_snntorch.nir", Some(5e-5)),
        [lif(4095, 205, 512), lif(409, 205, 1024)]
    );
}

#[test]
fn norse_convention_at_two_time_steps() {
    // Norse writes tau = 1 / tau_mem_inv = 10 ms, tau_syn = 5 ms, r = w_in = 1.
    // dt = 1e-3: LIF 10 steps, gain 1 / 10 -> vth = 256 / 0.1 = 2560; CubaLIF gain
    // (1 / 10) (1 / 5) = 0.02 -> vth 12800, du 818.
    assert_eq!(
        neurons("lif_norse.nir", Some(1e-3)),
        [lif(4095, 410, 2560), lif(818, 410, 12800)]
    );
    // dt = 0.5 ms: 20 steps, gain 0.05 -> 5120; CubaLIF (1 / 20) (1 / 10) -> 51200, du 409.
    assert_eq!(
        neurons("lif_norse.nir", Some(5e-4)),
        [lif(4095, 205, 5120), lif(409, 205, 51200)]
    );
}

#[test]
fn sinabs_convention_is_read_in_steps() {
    // sinabs writes tau in time steps (tau 10 and 20, r = 1): no --dt needed.
    assert_eq!(
        neurons("lif_sinabs.nir", None),
        [lif(4095, 410, 2560), lif(4095, 205, 5120)]
    );
    // A time step reads the same numbers as seconds: 10 s at dt = 1 s is the same file.
    assert_eq!(
        neurons("lif_sinabs.nir", Some(1.0)),
        neurons("lif_sinabs.nir", None)
    );
}

#[test]
fn seconds_without_a_time_step_name_the_node_and_ask_for_dt() {
    // Nodes are parsed in the file's (name) order: `cuba2` comes first.
    for (file, field) in [
        ("lif_snntorch.nir", "`tau_mem` = 0.001"),
        ("lif_norse.nir", "`tau_mem` = 0.01"),
    ] {
        let e = nir_error(load_nir(&fixture(file)));
        assert!(
            e.contains(file) && e.contains("node `cuba2` (CubaLIF)") && e.contains(field),
            "{e}"
        );
        assert!(e.contains("--dt SECONDS"), "{e}");
    }
}

#[test]
fn a_time_constant_below_one_step_is_an_error_with_its_values() {
    // Norse's 5 ms synaptic constant at dt = 10 ms is half a step.
    let e = nir_error(load_nir_dt(&fixture("lif_norse.nir"), Some(1e-2)));
    assert!(
        e.contains("node `cuba2` (CubaLIF)")
            && e.contains("`tau_syn` = 0.005 s")
            && e.contains("0.5000 time steps at --dt 0.01 s"),
        "{e}"
    );
    // A decay that rounds to nothing in 12 bits: 10 ms at dt = 1 us is 10000 steps.
    let e = nir_error(load_nir_dt(&fixture("lif_norse.nir"), Some(1e-6)));
    assert!(
        e.contains("node `cuba2` (CubaLIF)")
            && e.contains("10000 steps")
            && e.contains("dv = 0")
            && e.contains("--dt 0.000001"),
        "{e}"
    );
}

#[test]
fn bad_time_steps_are_errors() {
    for dt in [0.0, -1e-3, f64::NAN, f64::INFINITY] {
        let e = nir_error(load_nir_dt(&fixture("lif_norse.nir"), Some(dt)));
        assert!(e.contains("--dt") && e.contains("positive"), "{dt}: {e}");
    }
    // A native model has no time constants: a time step for it is refused, not ignored.
    let toml = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/ball-loihi2.toml");
    let e = load_dt(&toml, Some(1e-3)).unwrap_err().to_string();
    assert!(
        e.contains("ball-loihi2.toml") && e.contains("native model"),
        "{e}"
    );
}

#[test]
fn cli_dt_on_map_and_run() {
    let model = "tests/data/nir/lif_norse.nir";
    // `run` without --dt: exit 2, the node named (its decays cannot be worked out).
    let r = neurochip(&["run", "--chip", "loihi2", "--model", model, "--frames", "1"]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        r.stderr.contains("cuba2") && r.stderr.contains("--dt"),
        "{}",
        r.stderr
    );
    // `map` only counts resources: without --dt it maps, naming the nodes whose decays
    // are undetermined; with it, the JSON records the time step and names none.
    let r = neurochip(&["map", "--chip", "loihi2", "--model", model, "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let mut without: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(without["dt_s"], serde_json::Value::Null);
    assert_eq!(
        without["lif_decays_undetermined"],
        serde_json::json!(["cuba2", "lif1"])
    );
    let r = neurochip(&[
        "map", "--chip", "loihi2", "--model", model, "--dt", "1e-3", "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let mut v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["dt_s"], serde_json::json!(1e-3));
    assert_eq!(v["ok"], serde_json::json!(true));
    assert!(v.get("lif_decays_undetermined").is_none(), "{v}");
    // The resources do not depend on the decays: everything but the time step agrees.
    for x in [&mut v, &mut without] {
        let o = x.as_object_mut().unwrap();
        o.remove("dt_s");
        o.remove("lif_decays_undetermined");
    }
    assert_eq!(v, without);
    // The table says so too.
    let r = neurochip(&["map", "--chip", "loihi2", "--model", model]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stdout.contains("cuba2, lif1 are undetermined") && r.stdout.contains("--dt"),
        "{}",
        r.stdout
    );
    // Bad values are usage errors on both commands.
    for cmd in ["map", "run"] {
        for bad in ["0", "-0.001", "nan", "inf", "abc"] {
            let r = neurochip(&[cmd, "--chip", "loihi2", "--model", model, "--dt", bad]);
            assert_eq!(r.code, 2, "{cmd} --dt {bad}: {}", r.stderr);
            assert!(r.stderr.contains("--dt"), "{cmd} --dt {bad}: {}", r.stderr);
        }
    }
    // --dt with a native model is refused (exit 2), naming the file.
    let r = neurochip(&[
        "map",
        "--chip",
        "loihi2",
        "--model",
        "models/ball-loihi2.toml",
        "--dt",
        "1e-3",
    ]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        r.stderr.contains("ball-loihi2.toml") && r.stderr.contains("native"),
        "{}",
        r.stderr
    );
}

/// `track` and `plot` take `--dt` as `map` and `run` do: the same bad values are usage
/// errors, a native model refuses it, a NIR model reads its time constants at it.
#[test]
fn cli_dt_on_track_and_plot() {
    let dir = crate::common::tempdir("dt-track-plot");
    let svg = dir.join("run.svg");
    let svg = svg.to_str().unwrap();
    let nir_lif = "models/zoo/pilotnet-lif.nir";
    for bad in ["0", "-0.001", "nan", "inf", "abc"] {
        let cases: [Vec<&str>; 3] = [
            vec![
                "track",
                "--chip",
                "speck2f",
                "--model",
                "tests/data/nir/ball.nir",
            ],
            vec![
                "plot", "run", "--chip", "loihi2", "--model", nir_lif, "-o", svg,
            ],
            vec![
                "plot",
                "track",
                "--chip",
                "speck2f",
                "--model",
                "tests/data/nir/ball.nir",
                "-o",
                svg,
            ],
        ];
        for mut args in cases {
            args.extend(["--dt", bad]);
            let r = neurochip(&args);
            assert_eq!(r.code, 2, "{args:?}: {}", r.stderr);
            assert!(r.stderr.contains("--dt"), "{args:?}: {}", r.stderr);
        }
    }
    // A native model has no time constants: refused on both, naming the file.
    for args in [
        vec![
            "track",
            "--chip",
            "loihi2",
            "--model",
            "models/ball-loihi2.toml",
        ],
        vec!["track"],
        vec![
            "plot",
            "run",
            "--chip",
            "loihi2",
            "--model",
            "models/ball-loihi2.toml",
            "-o",
            svg,
        ],
    ] {
        let mut args = args;
        args.extend(["--dt", "1e-3", "--frames", "2"]);
        let r = neurochip(&args);
        assert_eq!(r.code, 2, "{args:?}: {}", r.stderr);
        assert!(
            r.stderr.contains(".toml") && r.stderr.contains("native"),
            "{args:?}: {}",
            r.stderr
        );
    }
    // PilotNet's NIR file writes tau = 0.02 s: without --dt `plot` names the node, with it
    // the figure is drawn (of one sparse 3 x 66 x 200 frame).
    let frame = dir.join("frame.npy");
    let px: Vec<u8> = (0..3 * 66 * 200).map(|i| u8::from(i % 13 == 0)).collect();
    std::fs::write(&frame, crate::common::npy_u8(&[3, 66, 200], &px)).unwrap();
    let frame = frame.to_str().unwrap();
    let base = [
        "plot", "run", "--chip", "loihi2", "--model", nir_lif, "--input", frame,
    ];
    let r = neurochip(&[&base[..], &["--steps", "2", "-o", svg]].concat());
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        r.stderr.contains("conv1_lif") && r.stderr.contains("--dt"),
        "{}",
        r.stderr
    );
    let r = neurochip(&[&base[..], &["--steps", "2", "--dt", "1e-3", "-o", svg]].concat());
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(std::fs::read_to_string(svg).unwrap().contains("<svg"));
    // The IF ball network has no time constants: `track` reads it the same with or
    // without --dt, and its JSON records the time step.
    let track = |dt: Option<&str>| {
        let mut args = vec![
            "track",
            "--chip",
            "speck2f",
            "--model",
            "tests/data/nir/ball.nir",
            "--frames",
            "3",
            "--json",
        ];
        if let Some(dt) = dt {
            args.extend(["--dt", dt]);
        }
        let r = neurochip(&args);
        assert_eq!(r.code, 0, "{}", r.stderr);
        serde_json::from_str::<serde_json::Value>(&r.stdout).unwrap()
    };
    let (with, without) = (track(Some("1e-3")), track(None));
    assert_eq!(with["dt_s"], serde_json::json!(1e-3));
    assert_eq!(without["dt_s"], serde_json::Value::Null);
    assert_eq!(with["tracks"], without["tracks"]);
    let _ = std::fs::remove_dir_all(&dir);
}
