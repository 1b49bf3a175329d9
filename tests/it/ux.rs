//! What users read: rejection messages with layer and hint, the memory budget, header
//! errors that name their line, option lists that say only what is done (issue 14).

use std::path::Path;

use crate::common::{neurochip, tempdir};
use neurochip::trace::{OpenOptions, Problem, Reader};

fn lines_with<'a>(text: &'a str, needle: &str) -> Vec<&'a str> {
    text.lines().filter(|l| l.contains(needle)).collect()
}

#[test]
fn map_text_names_each_violation_layer_and_its_hint() {
    let r = neurochip(&[
        "map",
        "--chip",
        "speck2f",
        "--model",
        "models/ball-loihi2.toml",
    ]);
    assert_eq!(r.code, 1, "{}", r.stderr);
    let text = r.stdout;
    // Every violation line names its layer.
    let violations = lines_with(&text, "violation [");
    assert_eq!(violations.len(), 6, "{text}");
    assert!(violations.iter().all(|l| l.contains("] layer ")), "{text}");
    // Golden text: the kernel-memory rule of sinabs, worked out for fc1 (16 input
    // channels, a 28x28 kernel, 64 filters, 65536 words in the largest core).
    let at = text
        .find("  violation [kernel_memory] layer fc1: ")
        .expect("kernel_memory on fc1");
    let two: Vec<&str> = text[at..].lines().take(2).collect();
    assert_eq!(
        two,
        [
            "  violation [kernel_memory] layer fc1: layer `fc1` needs 1048576 words of kernel memory; the largest core has 65536",
            "    hint: kernel memory is in_channels x 2^ceil(log2(kernel area)) x 2^ceil(log2(out_channels)) = 16 x 1024 x 64 words (a 28x28 kernel rounds up to 1024, 64 filters to 64); reduce out_channels to <= 4, or in_channels to <= 1",
        ]
    );
    assert!(text.contains(
        "  violation [kernel_size] layer fc1: kernel side 28 exceeds 16\n    hint: use a kernel side <= 16\n"
    ));
    assert!(text.contains(
        "  violation [unsupported_neuron] layer conv1: layer `conv1` uses `lif` neurons; speck2f supports if, multi_spike_if\n    hint: use one of the neuron kinds speck2f supports: if, multi_spike_if\n"
    ));
    // The hint is in the JSON too (an added key).
    let j = neurochip(&[
        "map",
        "--chip",
        "speck2f",
        "--model",
        "models/ball-loihi2.toml",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&j.stdout).unwrap();
    let km = v["violations"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["constraint"] == "kernel_memory")
        .unwrap();
    assert!(km["hint"]
        .as_str()
        .unwrap()
        .contains("reduce out_channels to <= 4"));
}

#[test]
fn map_prints_a_memory_budget_per_layer() {
    let r = neurochip(&[
        "map",
        "--chip",
        "speck2f",
        "--model",
        "models/ball-dynapcnn-trained.toml",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let t = r.stdout;
    assert!(t.contains("  memory budget:\n"), "{t}");
    // fc1 (16 channels x 8x8 -> 64 words x 2^4 ... as sinabs counts) fills core 2's 16 Ki
    // kernel words; fc2 sits on one of the 32 Ki-word cores.
    assert!(
        t.contains("  fc1        kernel            16384      16384   100 %\n"),
        "{t}"
    );
    assert!(
        t.contains("  fc2        kernel             8192      32768    25 %\n"),
        "{t}"
    );
    let budget_rows = |t: &str, kind: &str| {
        t.lines()
            .filter(|l| l.split_whitespace().nth(1) == Some(kind))
            .count()
    };
    assert_eq!(budget_rows(&t, "kernel"), 4);
    // Loihi: synapse words against the layer's cores, axons per core.
    let r = neurochip(&[
        "map",
        "--chip",
        "loihi2",
        "--model",
        "models/ball-loihi2.toml",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    for kind in ["synapse", "neurons", "input_axons", "output_axons"] {
        assert_eq!(budget_rows(&r.stdout, kind), 4, "{kind}: {}", r.stdout);
    }
    // Akida: the fullest NP's weight and input SRAM, in bytes. conv2 (3x3, 4 -> 4 filters,
    // 4-bit) holds one filter per NP: filters go in groups of 8 at 37.5 bits a 3x3 tap set,
    // 8 x 37.5 = 300 bits in one 800-bit block per input channel: 4 x 100 B = 400 B; its
    // input, 16 x 16 x 4 channels at 4 bits, is 512 B. fc1 (256 -> 64, 4-bit, stored in 6
    // bits): 64 x (192 + 16) = 13,312 B in 4-byte words of 48 data bits in 50: 13,868 B.
    let r = neurochip(&[
        "map",
        "--chip",
        "akd1000",
        "--model",
        "models/ball-akida.toml",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let t = &r.stdout;
    assert!(
        t.contains("  conv2      np_weights          400      44800     1 %\n"),
        "{t}"
    );
    assert!(
        t.contains("  conv2      np_input            512      43008     1 %\n"),
        "{t}"
    );
    assert!(
        t.contains("  fc1        np_weights        13868      44800    31 %\n"),
        "{t}"
    );
    // The HRC's layer has no NP memory row.
    assert_eq!(budget_rows(t, "np_weights"), 3, "{t}");
    // A rejected layer is flagged.
    let r = neurochip(&[
        "map",
        "--chip",
        "speck2f",
        "--model",
        "models/ball-loihi2.toml",
    ]);
    assert!(r
        .stdout
        .contains("  fc1        kernel          1048576      65536  1600 %  OVER\n"));
}

#[test]
fn trace_convert_lists_only_the_formats_it_writes() {
    let r = neurochip(&["trace", "convert", "--help"]);
    assert_eq!(r.code, 0);
    assert!(r.stdout.contains("csv") && r.stdout.contains("evt3"));
    let to: Vec<&str> = r
        .stdout
        .lines()
        .skip_while(|l| !l.trim_start().starts_with("--to"))
        .take_while(|l| !l.trim_start().starts_with("-o,"))
        .collect();
    let values: Vec<&str> = to
        .iter()
        .filter_map(|l| l.trim_start().strip_prefix("- "))
        .map(|l| l.split(':').next().unwrap())
        .collect();
    assert_eq!(values, ["csv", "evt3"], "{}", r.stdout);
    let d = tempdir("convert-to");
    let out = d.join("x.raw");
    let r = neurochip(&[
        "trace",
        "convert",
        "traces/rally.raw",
        "--to",
        "evt2",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_eq!(r.code, 2);
    assert!(
        r.stderr.contains("[possible values: csv, evt3]"),
        "{}",
        r.stderr
    );
}

fn evt3_file(dir: &Path, name: &str, header: &str, words: &[u16]) -> String {
    let mut b = header.as_bytes().to_vec();
    for w in words {
        b.extend_from_slice(&w.to_le_bytes());
    }
    let p = dir.join(name);
    std::fs::write(&p, b).unwrap();
    p.to_str().unwrap().to_string()
}

/// TIME_HIGH, a row, one event at x = 3.
const ONE_EVENT: [u16; 4] = [0x8000, 0x0005, 0x6001, 0x2003];

#[test]
fn malformed_header_geometry_is_an_error_naming_the_line_unless_overridden() {
    let d = tempdir("bad-geometry");
    let cases = [
        (
            "% evt 3.0\n% geometry 1280xABC\n",
            "header line 2 `% geometry 1280xABC`: height `ABC` is not a whole number",
        ),
        ("% evt 3.0\n% geometry 0x0\n", "header line 2 `% geometry 0x0`: width is 0"),
        (
            "% date 2024-01-01\n% evt 3.0\n% geometry 4096x720\n",
            "header line 3 `% geometry 4096x720`: width 4096 exceeds the 2048 pixels that evt3's 11-bit addresses reach",
        ),
        (
            "% evt 3.0\n% format EVT3;width=1280;height=-5\n",
            "header line 2 `% format EVT3;width=1280;height=-5`: height `-5` is not a whole number",
        ),
        (
            "% evt 3.0\n% geometry 1280\n",
            "header line 2 `% geometry 1280`: `1280` is not WIDTHxHEIGHT",
        ),
    ];
    for (i, (header, want)) in cases.iter().enumerate() {
        let f = evt3_file(&d, &format!("g{i}.raw"), header, &ONE_EVENT);
        let r = neurochip(&["trace", "info", &f]);
        assert_eq!(r.code, 2, "{header}");
        assert!(r.stderr.contains(want), "{header}: {}", r.stderr);
        assert!(r.stderr.contains("--geometry"), "{}", r.stderr);
        assert!(r.stderr.contains(&f), "names the file: {}", r.stderr);
        // --geometry overrides the header.
        let r = neurochip(&["trace", "info", &f, "--geometry", "16x8", "--json"]);
        assert_eq!(r.code, 0, "{header}: {}", r.stderr);
        let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        assert_eq!(
            (v["width"].as_u64(), v["events"].as_u64()),
            (Some(16), Some(1))
        );
    }
    // A good line still reads.
    let f = evt3_file(&d, "ok.raw", "% evt 3.0\n% geometry 16x8\n", &ONE_EVENT);
    assert_eq!(neurochip(&["trace", "info", &f]).code, 0);
}

#[test]
fn evt3_vector_before_any_base_is_an_error_or_counted_when_lenient() {
    let d = tempdir("vect-base");
    // TIME_HIGH, a row, VECT_12 with three lanes (no VECT_BASE_X yet), then a base and
    // a vector that are fine.
    let words = [0x8000, 0x0002, 0x4007, 0x3004, 0x5003];
    let f = evt3_file(&d, "v.raw", "% evt 3.0\n% geometry 64x48\n", &words);
    let r = neurochip(&["trace", "info", &f]);
    assert_eq!(r.code, 2);
    assert!(
        r.stderr
            .contains("corrupt_word: VECT_12 before any VECT_BASE_X"),
        "{}",
        r.stderr
    );
    assert!(
        r.stderr.contains("at byte 31"),
        "the word's offset: {}",
        r.stderr
    );
    let opts = OpenOptions {
        lenient: true,
        ..Default::default()
    };
    let mut rd = Reader::open(Path::new(&f), &opts).unwrap();
    let mut ev = Vec::new();
    while rd.read_batch(&mut ev).unwrap() > 0 {}
    assert_eq!(rd.stats().problem(Problem::CorruptWord), 1);
    let xs: Vec<u16> = ev.iter().map(|e| e.x).collect();
    assert_eq!(xs, [4, 5], "only the vector after the base gives events");
}

#[test]
fn frames_zero_is_an_error_everywhere() {
    let d = tempdir("frames-zero");
    let o = d.join("o.npy");
    let w = d.join("w.npz");
    let cases: Vec<Vec<&str>> = vec![
        vec!["run", "--frames", "0"],
        vec!["compare", "--frames", "0"],
        vec!["track", "--frames", "0"],
        vec!["table", "--frames", "0"],
        vec!["train", "-o", w.to_str().unwrap(), "--frames", "0"],
        vec![
            "trace",
            "frames",
            "traces/rally.raw",
            "-o",
            o.to_str().unwrap(),
            "--max-frames",
            "0",
        ],
    ];
    for args in &cases {
        let r = neurochip(args);
        assert_eq!(r.code, 2, "{args:?}: {}", r.stderr);
        assert!(
            r.stderr.contains("must be at least 1"),
            "{args:?}: {}",
            r.stderr
        );
    }
}

/// A `.npy` of `n` frames of 64 x 64, each with a few pixels set.
fn npy_frames(n: usize) -> Vec<u8> {
    let mut header =
        format!("{{'descr': '|u1', 'fortran_order': False, 'shape': ({n}, 64, 64), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for i in 0..n {
        let mut f = vec![0u8; 64 * 64];
        for k in 0..6 {
            f[(20 + i + k) * 64 + 30 + k] = 1;
        }
        out.extend_from_slice(&f);
    }
    out
}

#[test]
fn frames_applies_to_npy_sequences() {
    let d = tempdir("npy-frames");
    let p = d.join("seq.npy");
    std::fs::write(&p, npy_frames(5)).unwrap();
    let count = |extra: &[&str]| {
        let mut args = vec!["run", "--input", p.to_str().unwrap(), "--json"];
        args.extend_from_slice(extra);
        let r = neurochip(&args);
        assert_eq!(r.code, 0, "{}", r.stderr);
        let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        v["inferences_run"].as_u64().unwrap()
    };
    assert_eq!(count(&["--frames", "2"]), 2);
    assert_eq!(count(&[]), 5, "the default (20) takes all five");
}

#[test]
fn dynapcnn_rule_on_another_family_is_an_error() {
    for (chip, model) in [
        ("loihi2", "models/ball-loihi2.toml"),
        ("akd1000", "models/ball-akida.toml"),
    ] {
        for cmd in ["run", "track"] {
            let r = neurochip(&[
                cmd,
                "--chip",
                chip,
                "--model",
                model,
                "--dynapcnn-rule",
                "sinabs",
                "--frames",
                "1",
            ]);
            assert_eq!(r.code, 2, "{cmd} {chip}: {}", r.stderr);
            assert!(
                r.stderr.contains(&format!(
                    "--dynapcnn-rule sinabs applies to DynapCNN / Speck chips only; {chip} is a"
                )),
                "{}",
                r.stderr
            );
        }
    }
    // On DynapCNN it is what it was.
    let r = neurochip(&[
        "run",
        "--dynapcnn-rule",
        "sinabs",
        "--frames",
        "1",
        "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
}

#[test]
fn seed_is_documented_as_a_label() {
    let r = neurochip(&["run", "--help"]);
    assert!(
        r.stdout.contains("recorded in the report's `seed` key"),
        "{}",
        r.stdout
    );
}

// ---- figures: each parses as SVG and holds the elements it is about ----

/// Parses `svg` (panics with the parser's reason if it is not XML) and returns the
/// `(tag, text)` of every element.
fn svg_elements(svg: &str) -> Vec<(String, String)> {
    let doc = roxmltree::Document::parse(svg).expect("well-formed SVG");
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    doc.descendants()
        .filter(|n| n.is_element())
        .map(|n| {
            let text: String = n
                .children()
                .filter(|c| c.is_text())
                .map(|c| c.text().unwrap_or(""))
                .collect();
            (n.tag_name().name().to_string(), text)
        })
        .collect()
}

fn count(els: &[(String, String)], tag: &str) -> usize {
    els.iter().filter(|(t, _)| t == tag).count()
}

fn has_text(els: &[(String, String)], needle: &str) -> bool {
    els.iter().any(|(t, x)| t == "text" && x.contains(needle))
}

fn plot(args: &[&str], name: &str) -> Vec<(String, String)> {
    let d = tempdir(&format!("plot-{name}"));
    let out = d.join(format!("{name}.svg"));
    let mut a: Vec<&str> = args.to_vec();
    a.extend_from_slice(&["-o", out.to_str().unwrap()]);
    let r = neurochip(&a);
    assert_eq!(r.code, 0, "{args:?}: {}", r.stderr);
    svg_elements(&std::fs::read_to_string(&out).unwrap())
}

#[test]
fn plot_placement_draws_the_mesh_cores_links_and_legend() {
    let els = plot(&["plot", "placement", "--frames", "2"], "placement");
    // speck2f's 3x3 mesh of nodes, its 4 used cores drawn filled and outlined.
    assert!(
        count(&els, "rect") >= 9 + 2 * 4 + 4,
        "{}",
        count(&els, "rect")
    );
    for layer in [
        "conv1 (1 core",
        "conv2 (1 core",
        "fc1 (1 core",
        "fc2 (1 core",
    ] {
        assert!(has_text(&els, layer), "legend {layer}");
    }
    assert!(has_text(&els, "ball-dynapcnn-trained on speck2f"));
    // Used links: conv1 -> conv2 -> fc1 east, fc1 -> fc2 west twice and south.
    assert!(count(&els, "polyline") + count(&els, "path") + count(&els, "line") >= 4);
    // Loihi 2: many cores on shared nodes.
    let els = plot(
        &[
            "plot",
            "placement",
            "--chip",
            "loihi2",
            "--model",
            "models/ball-loihi2.toml",
            "--frames",
            "1",
        ],
        "placement-loihi",
    );
    // The legend gives each layer's core count as the mapper placed it.
    let r = neurochip(&[
        "map",
        "--chip",
        "loihi2",
        "--model",
        "models/ball-loihi2.toml",
        "--json",
    ]);
    let p: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let conv2 = p["layers"][1]["cores"].as_array().unwrap().len();
    assert!(conv2 > 1, "conv2 on {conv2} core(s)");
    assert!(has_text(&els, &format!("conv2 ({conv2} cores")));
}

#[test]
fn plot_run_has_four_panels_with_every_layer() {
    let els = plot(&["plot", "run", "--frames", "3"], "run");
    for caption in [
        "layer finish time, first inference",
        "synaptic operations per layer, first inference",
        "energy split, whole run",
        "busy time per core",
    ] {
        assert!(has_text(&els, caption), "{caption}");
    }
    for label in ["conv1", "conv2", "fc1", "fc2", "synapse", "static"] {
        assert!(has_text(&els, label), "{label}");
    }
    assert!(has_text(&els, "3 inference(s)"));
}

/// Every `<rect>` of `svg` as `(x, y, width, height, fill)`.
fn rects(svg: &str) -> Vec<(f64, f64, f64, f64, String)> {
    let doc = roxmltree::Document::parse(svg).expect("well-formed SVG");
    doc.descendants()
        .filter(|n| n.has_tag_name("rect"))
        .map(|n| {
            let num = |a: &str| n.attribute(a).and_then(|v| v.parse().ok()).unwrap_or(0.0);
            (
                num("x"),
                num("y"),
                num("width"),
                num("height"),
                n.attribute("fill").unwrap_or("").to_ascii_uppercase(),
            )
        })
        .collect()
}

#[test]
fn plot_run_draws_a_busy_timeline_row_per_core() {
    for (args, cores) in [
        (&["plot", "run", "--frames", "2"][..], 4),
        (
            &[
                "plot",
                "run",
                "--chip",
                "loihi2",
                "--model",
                "models/ball-loihi2.toml",
                "--frames",
                "1",
            ][..],
            0,
        ),
    ] {
        let d = tempdir(&format!("plot-timeline-{}", args.len()));
        let out = d.join("run.svg");
        let mut a = args.to_vec();
        a.extend_from_slice(&["-o", out.to_str().unwrap()]);
        let r = neurochip(&a);
        assert_eq!(r.code, 0, "{}", r.stderr);
        let svg = std::fs::read_to_string(&out).unwrap();
        let els = svg_elements(&svg);
        assert!(has_text(&els, "busy periods per core, inference 0"));
        // The rows: one band per core, spanning the inference's latency (the x axis).
        let band = format!(
            "#{:02X}{:02X}{:02X}",
            neurochip::plot::TIMELINE_BAND.0,
            neurochip::plot::TIMELINE_BAND.1,
            neurochip::plot::TIMELINE_BAND.2
        );
        let all = rects(&svg);
        let bands: Vec<_> = all.iter().filter(|r| r.4 == band).collect();
        // As many rows as the run's report lists cores.
        let mut run_args = vec!["run"];
        run_args.extend_from_slice(&args[2..]);
        run_args.push("--json");
        let rep: serde_json::Value = serde_json::from_str(&neurochip(&run_args).stdout).unwrap();
        let used = rep["cores"].as_array().unwrap().len();
        assert_eq!(bands.len(), used, "{args:?}");
        assert!(cores == 0 || used == cores, "{args:?}: {used} cores");
        let labels = els
            .iter()
            .filter(|(t, x)| t == "text" && x.trim().starts_with("core "))
            .count();
        assert_eq!(labels, bands.len(), "a label per row");
        // Every busy period lies inside its core's band: within the latency, on its row.
        let (x0, x1) = (bands[0].0, bands[0].0 + bands[0].2);
        let mut periods = 0;
        for r in &all {
            let row = bands
                .iter()
                .find(|b| r.1 >= b.1 - 1e-6 && r.1 + r.3 <= b.1 + b.3 + 1e-6);
            let Some(_) = row else { continue };
            if r.4 == band {
                continue;
            }
            assert!(
                r.0 >= x0 - 1e-6 && r.0 + r.2 <= x1 + 1e-6,
                "{r:?} outside [{x0}, {x1}]"
            );
            periods += 1;
        }
        assert!(periods >= bands.len(), "{periods} periods drawn");
    }
}

#[test]
fn plot_track_has_a_panel_per_chip() {
    let els = plot(&["plot", "track", "--frames", "40"], "track");
    for chip in [
        "speck2f: pixel error",
        "akd1000: pixel error",
        "loihi2: pixel error",
    ] {
        assert!(has_text(&els, chip), "{chip}");
    }
    assert!(has_text(&els, "truth x") && has_text(&els, "chip y"));
    // One dot per answered frame and axis at least, for the DynapCNN detector.
    assert!(count(&els, "circle") > 40, "{}", count(&els, "circle"));
}

#[test]
fn table_svg_shows_simulated_beside_paper() {
    let r = neurochip(&["table", "--frames", "3", "--format", "svg"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let els = svg_elements(&r.stdout);
    for t in [
        "detection error",
        "inference time",
        "simulated",
        "paper",
        "speck2f (sinabs)",
        "speck2f (chip)",
        "akd1000 (chip)",
        "loihi2 (chip)",
    ] {
        assert!(has_text(&els, t), "{t}");
    }
}

// ---- progress: on a terminal only, never with --json ----

/// Runs `neurochip ARGS` under `script`, which gives it a pseudo-terminal; `None` where
/// `script` (util-linux) is absent.
fn on_a_terminal(args: &[&str]) -> Option<String> {
    let bin = env!("CARGO_BIN_EXE_neurochip");
    let cmd = std::iter::once(bin)
        .chain(args.iter().copied())
        .collect::<Vec<_>>()
        .join(" ");
    let out = std::process::Command::new("script")
        .args(["-qec", &cmd, "/dev/null"])
        .current_dir(crate::common::root())
        .output()
        .ok()?;
    out.status.success().then_some(())?;
    Some(String::from_utf8_lossy(&out.stdout).into_owned())
}

#[test]
fn progress_shows_on_a_terminal_and_not_in_a_pipe() {
    let d = tempdir("progress");
    let out = d.join("r.csv");
    let args = [
        "trace",
        "convert",
        "traces/rally.raw",
        "--to",
        "csv",
        "-o",
        out.to_str().unwrap(),
    ];
    let piped = neurochip(&args);
    assert_eq!(piped.code, 0, "{}", piped.stderr);
    assert!(!piped.stderr.contains("converting"), "{}", piped.stderr);
    assert_eq!(
        piped.stderr.lines().count(),
        1,
        "only the summary: {}",
        piped.stderr
    );
    match on_a_terminal(&args) {
        Some(tty) => assert!(
            tty.contains("converting") && tty.contains(" events"),
            "{tty}"
        ),
        None => println!("skipping the terminal half: no `script`"),
    }
    // --json keeps stderr free of bars even on a terminal.
    if let Some(tty) = on_a_terminal(&["track", "--frames", "5", "--json"]) {
        assert!(!tty.contains("tracking up to"), "{tty}");
    }
    if let Some(tty) = on_a_terminal(&["track", "--frames", "5"]) {
        assert!(tty.contains("tracking up to 5 frames"), "{tty}");
    }
}

#[test]
fn train_progress_json_prints_one_line_per_epoch_to_stderr() {
    let d = tempdir("progress-json");
    let rec = d.join("t.raw");
    let r = neurochip(&[
        "synth",
        "-o",
        rec.to_str().unwrap(),
        "--duration-s",
        "0.4",
        "--flights",
        "1",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        !r.stderr.contains("synthesising"),
        "no ticker in a pipe: {}",
        r.stderr
    );
    let gt = d.join("t_gt.csv");
    let out = d.join("w.npz");
    let (rec, gt, out) = (
        rec.to_str().unwrap(),
        gt.to_str().unwrap(),
        out.to_str().unwrap(),
    );
    let r = neurochip(&[
        "train",
        "--input",
        rec,
        "--val",
        rec,
        "--val-gt",
        gt,
        "-o",
        out,
        "--epochs",
        "2",
        "--frames",
        "60",
        "--json",
        "--progress-json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let lines: Vec<serde_json::Value> = r
        .stderr
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect();
    assert_eq!(lines.len(), 2, "{}", r.stderr);
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["epoch"], i + 1);
        assert!(l["loss"].as_f64().is_some() && l["train_error_px"].as_f64().is_some());
    }
    // stdout is the one JSON report, as without the option, and agrees with the lines.
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["epochs"][1]["loss"], lines[1]["loss"]);
    // Without --progress-json, stderr stays silent under --json.
    let r = neurochip(&[
        "train", "--input", rec, "--val", rec, "--val-gt", gt, "-o", out, "--epochs", "1",
        "--frames", "60", "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert_eq!(r.stderr, "");
}

#[test]
fn docs_exist_and_the_readme_and_help_point_to_them() {
    let root = crate::common::root();
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let help = neurochip(&["help"]).stdout;
    for doc in [
        "model-format.md",
        "chip-format.md",
        "nir-support.md",
        "json-reports.md",
        "event-formats.md",
    ] {
        let text = std::fs::read_to_string(root.join("docs").join(doc)).unwrap();
        assert!(text.starts_with("# "), "{doc}");
        assert!(
            readme.contains(&format!("(docs/{doc})")),
            "README links {doc}"
        );
        assert!(help.contains(doc), "help mentions {doc}");
    }
    // The README's picture is a real SVG of the placement.
    assert!(readme.contains("(docs/placement-speck2f.svg)"));
    let els =
        svg_elements(&std::fs::read_to_string(root.join("docs/placement-speck2f.svg")).unwrap());
    assert!(has_text(&els, "ball-dynapcnn-trained on speck2f"));
}

#[test]
fn docs_name_every_chip_key_the_shipped_chips_use() {
    // Every key of every shipped chip file appears in the schema document.
    let root = crate::common::root();
    let doc = std::fs::read_to_string(root.join("docs/chip-format.md")).unwrap();
    for entry in std::fs::read_dir(root.join("chips")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let v: toml::Value = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let mut keys = Vec::new();
        fn walk(v: &toml::Value, keys: &mut Vec<String>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, x) in t {
                        keys.push(k.clone());
                        walk(x, keys);
                    }
                }
                toml::Value::Array(a) => a.iter().for_each(|x| walk(x, keys)),
                _ => {}
            }
        }
        walk(&v, &mut keys);
        for k in keys {
            let word = |c: char| c.is_ascii_alphanumeric() || c == '_';
            let named = doc
                .match_indices(k.as_str())
                .any(|(i, _)| !doc[..i].ends_with(word) && !doc[i + k.len()..].starts_with(word));
            assert!(
                named,
                "{}: key `{k}` is not in docs/chip-format.md",
                path.display()
            );
        }
    }
}

#[test]
fn a_classifier_reports_its_class() {
    let d = tempdir("classifier");
    let base =
        std::fs::read_to_string(crate::common::root().join("models/ball-dynapcnn.toml")).unwrap();
    // The ball network with a 10-way last layer, read as a classifier.
    let text = base
        .replace("[input]", "[output]\nkind = \"class\"\n\n[input]")
        .replace("out_features = 128", "out_features = 10");
    let model = d.join("cls.toml");
    std::fs::write(&model, &text).unwrap();
    let frames = d.join("f.npy");
    std::fs::write(&frames, npy_frames(2)).unwrap();
    let (m, f) = (model.to_str().unwrap(), frames.to_str().unwrap());
    let r = neurochip(&["run", "--model", m, "--input", f, "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let out = &v["output"];
    let counts: Vec<i64> = out["counts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_i64().unwrap())
        .collect();
    assert_eq!(counts.len(), 10);
    let best = counts.iter().max().unwrap();
    let want = counts.iter().position(|c| c == best).unwrap();
    assert_eq!(out["class"].as_u64(), Some(want as u64), "{out}");
    assert!(out["x"].is_null() && out["y"].is_null(), "{out}");
    let text_out = neurochip(&["run", "--model", m, "--input", f]).stdout;
    assert!(
        text_out.contains(&format!("last output (class)     {want:>10}")),
        "{text_out}"
    );
    // The ball models stay x / y, with no class key.
    let r = neurochip(&["run", "--frames", "1", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert!(v["output"].get("class").is_none() && v["output"]["x"].is_u64());
    // An unknown readout names the key.
    let bad = d.join("bad.toml");
    std::fs::write(
        &bad,
        base.replace("[input]", "[output]\nkind = \"heatmap\"\n\n[input]"),
    )
    .unwrap();
    let r = neurochip(&["map", "--chip", "speck2f", "--model", bad.to_str().unwrap()]);
    assert_eq!(r.code, 2);
    assert!(
        r.stderr.contains("output.kind") && r.stderr.contains("unknown readout `heatmap`"),
        "{}",
        r.stderr
    );
}

#[test]
fn track_and_table_progress_only_on_a_terminal_and_never_with_json() {
    // In a pipe: stderr stays empty (no bar, no escape codes).
    for args in [
        &["track", "--frames", "3"][..],
        &["track", "--frames", "3", "--json"][..],
        &["table", "--frames", "2"][..],
        &["table", "--frames", "2", "--format", "json"][..],
    ] {
        let r = neurochip(args);
        assert_eq!(r.code, 0, "{args:?}: {}", r.stderr);
        assert_eq!(r.stderr, "", "{args:?}");
    }
    // On a terminal: the bar counts frames; with JSON, none.
    if let Some(tty) = on_a_terminal(&["table", "--frames", "2"]) {
        assert!(
            tty.contains("simulating 2 frames") && tty.contains(" frames "),
            "{tty}"
        );
    }
    if let Some(tty) = on_a_terminal(&["table", "--frames", "2", "--format", "json"]) {
        assert!(!tty.contains("simulating"), "{tty}");
        let _: serde_json::Value = serde_json::from_str(tty.trim()).expect("only the JSON");
    }
    if let Some(tty) = on_a_terminal(&["track", "--frames", "3"]) {
        assert!(
            tty.contains("tracking up to 3 frames") && tty.contains(" frames "),
            "{tty}"
        );
    }
}

// ---- real time: frames processed slower than the frame period ----

#[test]
fn run_track_and_table_warn_when_a_frame_takes_longer_than_its_period() {
    // One step: ~0.3 ms of a 1 ms frame, in time; 8 steps: ~3 ms, late.
    let r = neurochip(&["run", "--frames", "2", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["realtime"]["frames"], 2);
    assert_eq!(v["realtime"]["late_frames"], 0);
    assert_eq!(v["realtime"]["frame_period_us"], 1000.0);
    assert!(!neurochip(&["run", "--frames", "2"])
        .stdout
        .contains("not real time"));
    let r = neurochip(&["run", "--frames", "2", "--steps", "8", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let late = v["realtime"]["late_frames"].as_u64().unwrap();
    assert!(late >= 1, "{}", v["realtime"]);
    assert!(v["realtime"]["worst_ratio"].as_f64().unwrap() > 1.0);
    let text = neurochip(&["run", "--frames", "2", "--steps", "8"]).stdout;
    assert!(
        text.contains(&format!(
            "warning: not real time: {late} of 2 inference(s) took longer than the 1000 us frame period"
        )),
        "{text}"
    );
    let track = [
        "track",
        "--chip",
        "speck2f",
        "--model",
        "models/ball-dynapcnn-trained.toml",
        "--frames",
        "3",
        "--steps",
        "8",
    ];
    let r = neurochip(&[&track[..], &["--json"]].concat());
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let rt = &v["tracks"][0]["realtime"];
    assert_eq!(rt["frames"], 3);
    assert!(rt["late_frames"].as_u64().unwrap() >= 1, "{rt}");
    let text = neurochip(&track).stdout;
    assert!(text.contains("warning: speck2f: not real time"), "{text}");
    let text = neurochip(&["table", "--frames", "2"]).stdout;
    assert!(
        text.contains("warning: speck2f (chip, reset, 8 steps): not real time"),
        "{text}"
    );
    assert!(
        !text.contains("(sinabs, reset, 1 steps): not real time"),
        "{text}"
    );
    let r = neurochip(&["table", "--frames", "2", "--format", "json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    for row in v["rows"].as_array().unwrap() {
        assert_eq!(row["realtime"]["frames"], 2, "{row}");
    }
}

/// Every accepted zoo placement stays within every NP memory it reports (`memory_budget`
/// in `map --json`), in both Akida modes, and the text table lines up long layer names.
#[test]
fn akida_zoo_placements_fit_their_memory_budget() {
    for model in [
        "models/zoo/ds-cnn-kws.toml",
        "models/zoo/vww-akidanet-0.25-96.toml",
        "models/zoo/mobilenet-1.0-224.toml",
    ] {
        for mode in ["minimal", "all-nps"] {
            let r = neurochip(&[
                "map",
                "--chip",
                "akd1000",
                "--model",
                model,
                "--akida-mode",
                mode,
                "--json",
            ]);
            assert_eq!(r.code, 0, "{model} {mode}: {}", r.stderr);
            let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
            let rows = v["memory_budget"].as_array().unwrap();
            assert!(rows.iter().any(|b| b["memory"] == "np_weights"), "{model}");
            assert!(rows.iter().any(|b| b["memory"] == "np_input"), "{model}");
            for b in rows {
                assert!(
                    b["used"].as_u64().unwrap() <= b["limit"].as_u64().unwrap(),
                    "{model} {mode}: {b}"
                );
            }
        }
    }
    let r = neurochip(&[
        "map",
        "--chip",
        "akd1000",
        "--model",
        "models/zoo/mobilenet-1.0-224.toml",
    ]);
    let header = r.stdout.lines().nth(1).unwrap();
    let row = r
        .stdout
        .lines()
        .find(|l| l.starts_with("  separable_12 "))
        .unwrap();
    // `neurons` ends in the same column in the header and in a long-named row.
    let end = |l: &str, w: &str| l.find(w).map(|i| i + w.len());
    assert_eq!(end(header, "neurons"), end(row, " 50176"), "{}", r.stdout);
}
