//! BrainChip's model zoo (models/zoo/) on the AKD1000: the NP counts BrainChip publishes
//! (minimal and all-NPs mapping), and a run of each network on its real input shape.

use neurochip::chip;
use neurochip::map::{self, AkidaMode, MapOptions};

use crate::common::{neurochip, root, tempdir};

fn nps(model: &str, mode: AkidaMode) -> (bool, usize, usize) {
    let chip = chip::load("akd1000").unwrap();
    let net = neurochip::model::load(&root().join("models/zoo").join(model)).unwrap();
    let p = map::map(
        &chip,
        &net,
        &MapOptions {
            akida_mode: mode,
            ..MapOptions::default()
        },
    );
    assert!(p.violations.is_empty(), "{model}: {:?}", p.violations);
    (
        p.ok,
        p.resources.nps.unwrap(),
        p.resources.sequences.unwrap(),
    )
}

#[test]
fn zoo_np_counts_match_the_published_ones() {
    // BrainChip docs (model zoo table, AKD1000): minimal 5 / 32 / 16 / 110 / 71, all-NPs
    // 65 / 68. The akida 2.19.3 virtual AKD1000 gives the same for these architectures
    // (MobileNetV1 1.0 in two sequences, hw_only=False), and 75 for VWW all-NPs.
    for (model, minimal, seqs, all) in [
        ("ds-cnn-kws.toml", 5, 1, Some(65)),
        ("akidanet-0.5-224.toml", 32, 1, Some(68)),
        // VWW all-NPs: not published; 75 on the virtual device (its classifier on an FNP2,
        // the 74 CNPs holding every FNP3-capable slot).
        ("vww-akidanet-0.25-96.toml", 16, 1, Some(75)),
        ("mobilenet-1.0-224.toml", 110, 2, None),
        ("yolov2-voc-akidanet-0.5-224.toml", 71, 1, None),
    ] {
        assert_eq!(
            nps(model, AkidaMode::Minimal),
            (true, minimal, seqs),
            "{model} minimal"
        );
        if let Some(all) = all {
            assert_eq!(
                nps(model, AkidaMode::AllNps),
                (true, all, 1),
                "{model} all-nps"
            );
        }
    }
}

/// A uint8 `.npy` of `shape` with a deterministic pattern of pixel values.
fn image(path: &std::path::Path, shape: &[usize]) {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let mut header = format!(
        "{{'descr': '|u1', 'fortran_order': False, 'shape': ({},), }}",
        dims.join(", ")
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    let n: usize = shape.iter().product();
    out.extend((0..n).map(|i| ((i * 2654435761) >> 24) as u8));
    std::fs::write(path, out).unwrap();
}

#[test]
fn zoo_networks_run_on_their_input_shapes() {
    let d = tempdir("zoo-run");
    for (model, shape) in [
        ("ds-cnn-kws.toml", vec![1, 49, 10]),
        ("vww-akidanet-0.25-96.toml", vec![3, 96, 96]),
        ("akidanet-0.5-224.toml", vec![3, 224, 224]),
        ("mobilenet-1.0-224.toml", vec![3, 224, 224]),
    ] {
        let p = d.join(format!("{model}.npy"));
        image(&p, &shape);
        let m = root().join("models/zoo").join(model);
        let r = neurochip(&[
            "run",
            "--chip",
            "akd1000",
            "--model",
            m.to_str().unwrap(),
            "--input",
            p.to_str().unwrap(),
            "--json",
        ]);
        assert_eq!(r.code, 0, "{model}: {}", r.stderr);
        let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        // Seeded random weights in Akida's integer range: activity reaches the last layer.
        let layers = v["layers"].as_array().unwrap();
        let last = layers.last().unwrap();
        assert!(
            last["spikes"].as_u64().unwrap() > 0,
            "{model}: silent output"
        );
        assert!(
            layers.iter().all(|l| l["synops"].as_u64().unwrap() > 0),
            "{model}: a silent layer"
        );
    }
}

#[test]
fn shrinking_an_np_memory_below_the_zoo_need_names_the_constraint() {
    let net = neurochip::model::load(&root().join("models/zoo/ds-cnn-kws.toml")).unwrap();
    // separable_1: one filter of a 3x3 separable over 64 channels at 4 bits needs
    // 64 x ceil((9 + 8) x 4 / 48) words x 50 bits = 800 B.
    let mut chip = chip::load("akd1000").unwrap();
    if let neurochip::chip::Family::Akida(a) = &mut chip.family {
        a.np_weight_memory_bytes = 799;
    }
    let p = map::map(&chip, &net, &MapOptions::default());
    let v = p
        .violations
        .iter()
        .find(|v| v.constraint == "cnp_weight_memory")
        .expect("cnp_weight_memory");
    assert_eq!(v.layer.as_deref(), Some("separable_1"));
    assert_eq!(v.needed, Some(800.0));
    // Input SRAM: the AkidaNet 0.5/224 conv_1 (112 x 112 x 16 at 4 bits) is split over more
    // NPs when an NP's input SRAM shrinks.
    let net = neurochip::model::load(&root().join("models/zoo/akidanet-0.5-224.toml")).unwrap();
    let count = |sram: u64| {
        let mut chip = chip::load("akd1000").unwrap();
        if let neurochip::chip::Family::Akida(a) = &mut chip.family {
            a.np_input_memory_bytes = Some(sram);
        }
        let p = map::map(
            &chip,
            &net,
            &MapOptions {
                akida_mode: AkidaMode::Minimal,
                ..MapOptions::default()
            },
        );
        p.layers[1].cores.len()
    };
    assert!(
        count(43008 / 4) > count(43008),
        "{} vs {}",
        count(43008 / 4),
        count(43008)
    );
}

#[test]
fn akd1500_counts_match_brainchips_benchmarks_with_the_hrc() {
    // BrainChip's AKD1500 benchmarks (brainchip_devhub `akida1/model_zoo/*/docs/metrics.json`)
    // count every layer's `mapping.nps`, the HRC's included (`get_mapping_stats`): VWW 17 /
    // 29, AkidaNet 0.5/224 33 / 33. akida's own `Model.summary()` leaves the HRC out, as
    // `resources.nps` does; `resources.hrc` is the difference. The akida 2.19.3 virtual
    // AKD1500 maps these architectures (and the zoo DS-CNN: 6 / 30, its dense head) layer by
    // layer as below.
    let chip = chip::load("akd1500").unwrap();
    for (model, mode, nps, layers) in [
        (
            "vww-akidanet-0.25-96.toml",
            AkidaMode::Minimal,
            16,
            vec![0, 2, 2, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
        ),
        (
            "vww-akidanet-0.25-96.toml",
            AkidaMode::AllNps,
            28,
            vec![0, 2, 2, 1, 1, 1, 2, 2, 2, 2, 2, 2, 4, 4, 1],
        ),
        ("ds-cnn-kws.toml", AkidaMode::Minimal, 5, vec![]),
        ("ds-cnn-kws.toml", AkidaMode::AllNps, 29, vec![]),
        ("akidanet-0.5-224.toml", AkidaMode::Minimal, 32, vec![]),
        ("akidanet-0.5-224.toml", AkidaMode::AllNps, 32, vec![]),
    ] {
        let net = neurochip::model::load(&root().join("models/zoo").join(model)).unwrap();
        let p = map::map(
            &chip,
            &net,
            &MapOptions {
                akida_mode: mode,
                ..MapOptions::default()
            },
        );
        assert!(p.ok, "{model} {mode:?}: {:?}", p.violations);
        assert_eq!(p.resources.nps, Some(nps), "{model} {mode:?}");
        assert_eq!(p.resources.hrc, Some(1), "{model} {mode:?}");
        assert_eq!(p.resources.passes.as_ref().map(Vec::len), Some(1));
        if !layers.is_empty() {
            let got: Vec<usize> = p.layers.iter().map(|l| l.cores.len()).collect();
            assert_eq!(got, layers, "{model} {mode:?}");
        }
    }
    // InputData (the input feeds CNPs directly): no HRC.
    let d = tempdir("zoo-hrc");
    let m = crate::common::write(
        &d,
        "data.toml",
        "schema_version = 1\nname = \"data\"\n[input]\nshape = [2, 12, 12]\nbits = 2\n\
         type = \"data\"\n[weights]\nseed = 3\n[[layer]]\nname = \"c\"\nkind = \"conv2d\"\n\
         out_channels = 8\nkernel = 3\npadding = \"same\"\nquant = { weight_bits = 4 }\n",
    );
    let r = neurochip(&[
        "map",
        "--chip",
        "akd1500",
        "--model",
        m.to_str().unwrap(),
        "--akida-mode",
        "minimal",
        "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["resources"]["hrc"], 0, "{}", r.stdout);
    assert_eq!(v["resources"]["nps"], 1, "{}", r.stdout);
}
