//! Bad chip files, bad models, bad weights: each a clear error with exit 2, never a panic.

use crate::common::{neurochip, npy_f32, root, tempdir, write};
use std::path::Path;

fn speck_text() -> String {
    std::fs::read_to_string(root().join("chips/speck2f.toml")).unwrap()
}

/// Runs `map` on `args`; checks exit 2, that stderr names `file` and that nothing
/// panicked; returns stderr.
fn map_error(args: &[&str], file: &str) -> String {
    let mut all = vec!["map"];
    all.extend_from_slice(args);
    let r = neurochip(&all);
    assert_eq!(r.code, 2, "stdout {}\nstderr {}", r.stdout, r.stderr);
    assert!(
        r.stderr.contains(file),
        "error names the file: {}",
        r.stderr
    );
    assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
    r.stderr
}

/// Maps the ball model onto a chip file with `text`; returns stderr after checking exit 2.
fn chip_error(name: &str, text: &str) -> String {
    let d = tempdir(name);
    let p = write(&d, "chip.toml", text);
    map_error(
        &[
            "--chip",
            p.to_str().unwrap(),
            "--model",
            "models/ball-dynapcnn.toml",
        ],
        "chip.toml",
    )
}

/// Maps a model file with `text` onto speck2f; returns stderr after checking exit 2.
fn model_error(name: &str, text: &str) -> String {
    let d = tempdir(name);
    let p = write(&d, "model.toml", text);
    map_error(
        &["--chip", "speck2f", "--model", p.to_str().unwrap()],
        "model.toml",
    )
}

fn line_of(text: &str, needle: &str) -> usize {
    text.lines().position(|l| l.contains(needle)).unwrap() + 1
}

#[test]
fn malformed_chip_toml() {
    let text = speck_text().replace("rows = 3", "rows = = 3");
    let err = chip_error("malformed", &text);
    assert!(
        err.contains(&format!(":{}", line_of(&text, "rows = = 3"))),
        "{err}"
    );
}

#[test]
fn unknown_chip_key_names_line_and_key() {
    let text = speck_text().replace("max_kernel = 16", "max_kernel = 16\nmax_kernal = 16");
    let err = chip_error("unknown-key", &text);
    assert!(err.contains("max_kernal"), "{err}");
    assert!(
        err.contains(&format!(":{}", line_of(&text, "max_kernal"))),
        "{err}"
    );
}

#[test]
fn wrong_type_and_negative_values() {
    let err = chip_error(
        "wrong-type",
        &speck_text().replace("max_padding = 7", "max_padding = \"seven\""),
    );
    assert!(
        err.contains("max_padding") || err.contains("invalid type"),
        "{err}"
    );
    let text = speck_text().replacen(
        "kernel_memory_words = 16384",
        "kernel_memory_words = -16384",
        1,
    );
    let err = chip_error("negative", &text);
    assert!(
        err.contains("dynapcnn.cores[0].kernel_memory_words"),
        "{err}"
    );
    assert!(
        err.contains(&format!(":{}", line_of(&text, "-16384"))),
        "{err}"
    );
}

#[test]
fn zero_and_absurd_chip_sizes() {
    let loihi = std::fs::read_to_string(root().join("chips/loihi.toml")).unwrap();
    let text = loihi.replace("cores = 128 ", "cores = 0 ");
    let d = tempdir("zero-cores");
    let p = write(&d, "chip.toml", &text);
    let r = neurochip(&[
        "map",
        "--chip",
        p.to_str().unwrap(),
        "--model",
        "models/ball-loihi2.toml",
    ]);
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains("loihi.cores"), "{}", r.stderr);
    let err = chip_error(
        "empty-cores",
        &speck_text().replace("ids = [0, 1, 2]", "ids = []"),
    );
    assert!(err.contains("ids"), "{err}");
    let err = chip_error(
        "absurd",
        &speck_text().replace("max_kernel = 16", "max_kernel = 1099511627776"),
    );
    assert!(err.contains("max_kernel"), "{err}");
    let err = chip_error(
        "nan",
        &speck_text().replace("synop_pj = 10.0", "synop_pj = nan"),
    );
    assert!(err.contains("synop_pj"), "{err}");
    let err = chip_error(
        "family",
        &speck_text().replace("family = \"dynapcnn\"", "family = \"truenorth\""),
    );
    assert!(err.contains("truenorth"), "{err}");
}

#[test]
fn unknown_chip_name_lists_shipped_chips() {
    let r = neurochip(&[
        "map",
        "--chip",
        "nosuchchip",
        "--model",
        "models/ball-dynapcnn.toml",
    ]);
    assert_eq!(r.code, 2);
    assert!(
        r.stderr.contains("speck2f") && r.stderr.contains("nosuchchip"),
        "{}",
        r.stderr
    );
}

#[test]
fn usage_errors_exit_2() {
    assert_eq!(neurochip(&["map", "--chip", "speck2f"]).code, 2);
    assert_eq!(neurochip(&["map", "--bogus"]).code, 2);
    assert_eq!(neurochip(&["frobnicate"]).code, 2);
    assert_eq!(neurochip(&["--help"]).code, 0);
}

const HEAD: &str = "schema_version = 1\nname = \"t\"\n[input]\nshape = [1, 8, 8]\n";

#[test]
fn absurd_kernel_is_rejected() {
    let err = model_error(
        "kernel",
        &format!("{HEAD}[[layer]]\nname = \"c\"\nkind = \"conv2d\"\nout_channels = 2\nkernel = 1099511627776\n"),
    );
    assert!(err.contains("layer[0].kernel"), "{err}");
}

#[test]
fn shapes_that_do_not_chain_name_the_layer() {
    let err = model_error(
        "chain",
        &format!(
            "{HEAD}[[layer]]\nname = \"c1\"\nkind = \"conv2d\"\nout_channels = 2\nkernel = 5\n[[layer]]\nname = \"c2\"\nkind = \"conv2d\"\nout_channels = 2\nkernel = 5\n"
        ),
    );
    assert!(err.contains("`c2`") && err.contains("2x4x4"), "{err}");
    let err = model_error(
        "sum",
        &format!(
            "{HEAD}[[layer]]\nname = \"a\"\nkind = \"conv2d\"\nout_channels = 2\nkernel = 3\n[[layer]]\nname = \"b\"\nkind = \"conv2d\"\nout_channels = 2\nkernel = 5\ninputs = [\"input\"]\n[[layer]]\nname = \"c\"\nkind = \"linear\"\nout_features = 2\ninputs = [\"a\", \"b\"]\n"
        ),
    );
    assert!(
        err.contains("`c`") && err.contains("different shapes"),
        "{err}"
    );
}

#[test]
fn bad_model_keys_and_references() {
    let err = model_error(
        "kind",
        &format!("{HEAD}[[layer]]\nname = \"c\"\nkind = \"conv3d\"\n"),
    );
    assert!(err.contains("conv3d"), "{err}");
    let err = model_error(
        "ref",
        &format!("{HEAD}[[layer]]\nname = \"c\"\nkind = \"flatten\"\ninputs = [\"nope\"]\n"),
    );
    assert!(err.contains("nope"), "{err}");
    let err = model_error(
        "typo",
        &format!("{HEAD}[[layer]]\nname = \"c\"\nkind = \"linear\"\nout_feature = 3\n"),
    );
    assert!(err.contains("out_feature"), "{err}");
    let err = model_error(
        "neuron",
        &format!("{HEAD}[[layer]]\nname = \"c\"\nkind = \"linear\"\nout_features = 3\nneuron = {{ kind = \"if\", threshold = nan }}\n"),
    );
    assert!(err.contains("threshold"), "{err}");
    let err = model_error("empty", HEAD);
    assert!(err.contains("no layers"), "{err}");
}

fn weight_model(dir: &Path, weights: &str) -> std::path::PathBuf {
    write(
        dir,
        "model.toml",
        &format!("{HEAD}[weights]\nfile = \"{weights}\"\n[[layer]]\nname = \"fc\"\nkind = \"linear\"\nout_features = 2\nneuron = {{ kind = \"if\", threshold = 1.0 }}\n"),
    )
}

#[test]
fn weights_load_and_nan_is_rejected() {
    let d = tempdir("weights-ok");
    std::fs::create_dir_all(d.join("w")).unwrap();
    std::fs::write(
        d.join("w/fc.weight.npy"),
        npy_f32(&[2, 64], &vec![0.5; 128]),
    )
    .unwrap();
    let m = weight_model(&d, "w");
    let r = neurochip(&[
        "map",
        "--chip",
        "speck2f",
        "--model",
        m.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);

    let d = tempdir("weights-nan");
    std::fs::create_dir_all(d.join("w")).unwrap();
    let mut data = vec![0.5; 128];
    data[77] = f32::NAN;
    std::fs::write(d.join("w/fc.weight.npy"), npy_f32(&[2, 64], &data)).unwrap();
    let m = weight_model(&d, "w");
    let r = neurochip(&["map", "--chip", "speck2f", "--model", m.to_str().unwrap()]);
    assert_eq!(r.code, 2);
    assert!(
        r.stderr.contains("fc.weight") && r.stderr.contains("77"),
        "{}",
        r.stderr
    );

    let d = tempdir("weights-shape");
    std::fs::create_dir_all(d.join("w")).unwrap();
    std::fs::write(
        d.join("w/fc.weight.npy"),
        npy_f32(&[3, 64], &vec![0.5; 192]),
    )
    .unwrap();
    let m = weight_model(&d, "w");
    let r = neurochip(&["map", "--chip", "speck2f", "--model", m.to_str().unwrap()]);
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains("[3, 64]"), "{}", r.stderr);

    let d = tempdir("weights-truncated");
    std::fs::create_dir_all(d.join("w")).unwrap();
    let full = npy_f32(&[2, 64], &vec![0.5; 128]);
    std::fs::write(d.join("w/fc.weight.npy"), &full[..full.len() - 10]).unwrap();
    let m = weight_model(&d, "w");
    let r = neurochip(&["map", "--chip", "speck2f", "--model", m.to_str().unwrap()]);
    assert_eq!(r.code, 2, "{}", r.stdout);
    assert!(r.stderr.contains("fc.weight"), "{}", r.stderr);
}

#[test]
fn corrupt_npz_is_an_error() {
    let d = tempdir("npz");
    std::fs::write(d.join("w.npz"), b"PK\x03\x04 this is not a zip archive").unwrap();
    let m = weight_model(&d, "w.npz");
    let r = neurochip(&["map", "--chip", "speck2f", "--model", m.to_str().unwrap()]);
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains("w.npz"), "{}", r.stderr);
}

#[test]
fn bad_nir_files_exit_2() {
    for f in ["cycle", "dangling", "nan_weight", "unsupported"] {
        let p = root().join(format!("tests/data/nir/{f}.nir"));
        if !p.exists() {
            continue;
        }
        let r = neurochip(&["map", "--chip", "speck2f", "--model", p.to_str().unwrap()]);
        assert_eq!(r.code, 2, "{f}: {}", r.stdout);
        assert!(r.stderr.contains(&format!("{f}.nir")), "{f}: {}", r.stderr);
        assert!(!r.stderr.contains("panicked"), "{f}: {}", r.stderr);
    }
    let d = tempdir("nir-truncated");
    let full = std::fs::read(root().join("tests/data/nir/ball.nir")).unwrap();
    std::fs::write(d.join("cut.nir"), &full[..full.len() / 3]).unwrap();
    let r = neurochip(&[
        "map",
        "--chip",
        "speck2f",
        "--model",
        d.join("cut.nir").to_str().unwrap(),
    ]);
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains("cut.nir"), "{}", r.stderr);
}

#[test]
fn akida_np_nodes_must_lie_on_the_mesh_once() {
    let text = std::fs::read_to_string(root().join("chips/akd1000.toml")).unwrap();
    let dup = text.replacen(
        "node = [1, 4], first_slot = 0",
        "node = [1, 3], first_slot = 0",
        1,
    );
    let d = tempdir("np-dup");
    let p = write(&d, "chip.toml", &dup);
    let r = neurochip(&[
        "map",
        "--chip",
        p.to_str().unwrap(),
        "--model",
        "models/ball-akida.toml",
    ]);
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains("given twice"), "{}", r.stderr);
    let off = text.replacen(
        "node = [5, 5], first_slot = 1",
        "node = [6, 5], first_slot = 1",
        1,
    );
    let p = write(&d, "chip.toml", &off);
    let r = neurochip(&[
        "map",
        "--chip",
        p.to_str().unwrap(),
        "--model",
        "models/ball-akida.toml",
    ]);
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains("outside"), "{}", r.stderr);
    // The shipped layout: NP 0 is slot 0 of the vendor's node (1, 3).
    let chip = neurochip::chip::load("akd1000").unwrap();
    assert_eq!(chip.mesh.coords(0), (0, 2));
    assert_eq!(chip.mesh.hops(0, 4), 1);
}

/// Loihi 2's encoding, partition and step-model keys: a wrong word or value names the key
/// and what it takes.
#[test]
fn bad_loihi2_encoding_keys() {
    let l2 = std::fs::read_to_string(root().join("chips/loihi2.toml")).unwrap();
    let cases = [
        (
            "conv_synapses = \"shared_kernel\"",
            "conv_synapses = \"tiled\"",
            "loihi.conv_synapses",
        ),
        (
            "partition = \"spatial\"",
            "partition = \"random\"",
            "loihi.partition",
        ),
        (
            "step_model = \"max_terms\"",
            "step_model = \"sum\"",
            "loihi.step_model",
        ),
        (
            "lif_update = \"parallel\"",
            "lif_update = \"magic\"",
            "loihi.lif_update",
        ),
        (
            "synmem_read_ns = 3.5",
            "synmem_read_ns = -1.0",
            "loihi.synmem_read_ns",
        ),
        (
            "synmem_read_ns = 3.5",
            "synmem_read_ns = nan",
            "loihi.synmem_read_ns",
        ),
        (
            "conv_axon_bits = 23",
            "conv_axon_bits = -3",
            "loihi.conv_axon_bits",
        ),
        (
            "lif_state_words = 1",
            "lif_state_words = 0",
            "loihi.lif_state_words",
        ),
        (
            "\nif_state_words = 1",
            "\nif_state_words = -2",
            "loihi.if_state_words",
        ),
        (
            "neuron_state_words = 8192",
            "neuron_state_words = -1",
            "loihi.neuron_state_words",
        ),
    ];
    for (i, (from, to, key)) in cases.iter().enumerate() {
        assert!(l2.contains(from), "{from}");
        let d = tempdir(&format!("loihi2-key-{i}"));
        let p = write(&d, "chip.toml", &l2.replace(from, to));
        let r = neurochip(&[
            "map",
            "--chip",
            p.to_str().unwrap(),
            "--model",
            "models/ball-loihi2.toml",
        ]);
        assert_eq!(r.code, 2, "{to}: {}", r.stderr);
        assert!(
            r.stderr.contains(key) && r.stderr.contains("chip.toml"),
            "{to}: {}",
            r.stderr
        );
        assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
    }
}
