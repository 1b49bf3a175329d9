//! The mapper on the shipped chips and ball models: the numbers the vendor tools give.

use crate::common::neurochip;
use serde_json::Value;

fn map_json(chip: &str, model: &str, extra: &[&str]) -> (i32, Value) {
    let mut args = vec!["map", "--chip", chip, "--model", model, "--json"];
    args.extend_from_slice(extra);
    let r = neurochip(&args);
    let v: Value = serde_json::from_str(&r.stdout)
        .unwrap_or_else(|e| panic!("bad JSON ({e}): {}\n{}", r.stdout, r.stderr));
    (r.code, v)
}

fn col(v: &Value, key: &str) -> Vec<Value> {
    v["layers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l[key].clone())
        .collect()
}

#[test]
fn dynapcnn_ball_on_speck2f_matches_sinabs() {
    let (code, v) = map_json("speck2f", "models/ball-dynapcnn.toml", &[]);
    assert_eq!(code, 0);
    assert_eq!(v["ok"], true);
    assert_eq!(v["chip"], "speck2f");
    assert_eq!(v["model"], "ball-dynapcnn");
    let cores: Vec<Value> = col(&v, "cores");
    assert_eq!(
        cores,
        vec![
            serde_json::json!([0]),
            serde_json::json!([1]),
            serde_json::json!([2]),
            serde_json::json!([3])
        ]
    );
    let k: Vec<u64> = col(&v, "kernel_memory")
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    let n: Vec<u64> = col(&v, "neuron_memory")
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    assert_eq!(k, vec![128, 256, 16384, 8192]);
    assert_eq!(n, vec![4096, 1024, 64, 128]);
    assert_eq!(v["resources"]["cores"], 4);
    assert!(v["violations"].as_array().unwrap().is_empty());
    assert_eq!(
        v["layers"][0]["members"],
        serde_json::json!(["conv1", "pool1"])
    );
}

#[test]
fn loihi_width_variant_is_rejected_on_speck2f_for_kernel_memory() {
    let (code, v) = map_json("speck2f", "models/ball-loihi2.toml", &[]);
    assert_eq!(code, 1);
    assert_eq!(v["ok"], false);
    let viol = v["violations"].as_array().unwrap();
    let km = viol
        .iter()
        .find(|x| x["constraint"] == "kernel_memory")
        .expect("a kernel_memory violation");
    assert_eq!(km["layer"], "fc1");
    assert_eq!(km["needed"].as_f64().unwrap(), (16u64 << 16) as f64);
    assert_eq!(km["limit"].as_f64().unwrap(), 65536.0);
    // Every other broken rule is listed too: LIF neurons, the 28x28 kernel of fc1.
    assert!(viol.iter().any(|x| x["constraint"] == "unsupported_neuron"));
    assert!(viol.iter().any(|x| x["constraint"] == "kernel_size"));
}

#[test]
fn akida_ball_modes() {
    let (code, v) = map_json(
        "akd1000",
        "models/ball-akida.toml",
        &["--akida-mode", "minimal"],
    );
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["resources"]["nps"], 3);
    assert_eq!(v["resources"]["sequences"], 1);
    assert_eq!(
        v["resources"]["nps_by_type"],
        serde_json::json!({"cnp1": 1, "fnp3": 2})
    );
    let (code, v) = map_json("akd1000", "models/ball-akida.toml", &[]);
    assert_eq!(code, 0);
    assert_eq!(v["mode"], "all-nps");
    assert_eq!(v["resources"]["nps"], 6);
    assert_eq!(v["resources"]["sequences"], 1);
    assert_eq!(
        v["resources"]["nps_by_type"],
        serde_json::json!({"cnp1": 4, "fnp3": 2})
    );
    assert_eq!(v["layers"][0]["np_types"], serde_json::json!(["hrc"]));
    assert_eq!(v["layers"][0]["cores"], serde_json::json!([]));
}

#[test]
fn loihi2_ball_maps_with_cores_and_synapse_memory() {
    let (code, v) = map_json("loihi2", "models/ball-loihi2.toml", &[]);
    assert_eq!(code, 0, "{v}");
    let cores = v["resources"]["cores"].as_u64().unwrap();
    assert!((4..=128).contains(&cores), "{cores}");
    let total: u64 = col(&v, "synapse_memory_words")
        .iter()
        .map(|x| x.as_u64().unwrap())
        .sum();
    assert_eq!(
        v["resources"]["synapse_memory_words"].as_u64().unwrap(),
        total
    );
    // fc1 (12544 inputs x 64 outputs, 8-bit dense) is the memory-bound layer: every input
    // axon costs ceil((s * 8 + 10) / 64) words for s neurons per core.
    let fc1 = &v["layers"][2];
    assert_eq!(fc1["name"], "fc1");
    let s = fc1["neurons_per_core"].as_u64().unwrap();
    let per_core = 12544 * (s * 8 + 10).div_ceil(64);
    assert!(per_core <= 24576);
    assert!(
        12544 * ((s + 1) * 8 + 10).div_ceil(64) > 24576,
        "the split is the largest that fits"
    );
    assert!(!v["resources"]["hops"].as_array().unwrap().is_empty());
}

#[test]
fn default_job_maps_all_three_ball_models() {
    let r = neurochip(&["map"]);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    for m in [
        "ball-dynapcnn-trained on speck2f: maps",
        "ball-akida-trained on akd1000 (mode all-nps): maps",
        "ball-loihi2-trained on loihi2: maps",
    ] {
        assert!(r.stdout.contains(m), "{m} missing in\n{}", r.stdout);
    }
}

#[test]
fn chips_lists_every_shipped_chip() {
    let r = neurochip(&["chips", "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let v: Value = serde_json::from_str(&r.stdout).unwrap();
    let names: Vec<&str> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        vec!["akd1000", "akd1500", "dynapcnn", "loihi", "loihi2", "speck2f"]
    );
    let r = neurochip(&["chips"]);
    assert_eq!(r.code, 0);
    assert!(r.stdout.contains("speck2f"));
}

#[test]
fn chip_path_works_like_a_name() {
    let (code, v) = map_json("chips/speck2f.toml", "models/ball-dynapcnn.toml", &[]);
    assert_eq!(code, 0);
    assert_eq!(v["chip"], "speck2f");
}

/// An Akida network: HRC input conv, one CNP conv, then fully-connected layers.
fn akida_net(cin: usize, k: usize, fc: &[(usize, u32)]) -> String {
    let mut t = format!(
        "schema_version = 1\nname = \"probe\"\n[input]\nshape = [1, 16, 16]\n\
         [[layer]]\nname = \"in\"\nkind = \"conv2d\"\nout_channels = {cin}\nkernel = 3\npadding = \"same\"\n\
         neuron = {{ kind = \"akida\", act_bits = 4 }}\nquant = {{ weight_bits = 8 }}\n\
         [[layer]]\nname = \"c\"\nkind = \"conv2d\"\nout_channels = 4\nkernel = {k}\npadding = \"same\"\n\
         neuron = {{ kind = \"akida\", act_bits = 4 }}\nquant = {{ weight_bits = 4 }}\n"
    );
    for (i, (units, bits)) in fc.iter().enumerate() {
        t += &format!(
            "[[layer]]\nname = \"fc{i}\"\nkind = \"linear\"\nout_features = {units}\n\
             neuron = {{ kind = \"akida\", act_bits = 4 }}\nquant = {{ weight_bits = {bits} }}\n"
        );
    }
    t
}

fn map_text(chip: &str, text: &str, name: &str) -> (i32, Value) {
    let d = crate::common::tempdir(name);
    let p = crate::common::write(&d, "m.toml", text);
    map_json(chip, p.to_str().unwrap(), &["--akida-mode", "minimal"])
}

/// Outcomes the akida 2.19.3 engine gives for the same layers (probed on its virtual
/// AKD1000): which filters fit a CNP, and when an FC layer's weights leave the FNP3.
#[test]
fn akida_rules_agree_with_the_vendor_engine() {
    // 3x3 filters over 512 input channels at 4 bits are "too big to fit in a CNP"; 448 fit.
    // (The HRC takes at most 512 filters of 3x3 over one channel.)
    let (code, v) = map_text("akd1000", &akida_net(512, 3, &[(10, 4)]), "cnp512");
    assert_eq!(code, 1);
    assert!(
        v["violations"]
            .as_array()
            .unwrap()
            .iter()
            .any(|x| x["constraint"] == "cnp_weight_memory"),
        "{v}"
    );
    let (code, v) = map_text("akd1000", &akida_net(448, 3, &[(10, 4)]), "cnp448");
    assert_eq!(code, 0, "{v}");
    // 1x1 over 512 channels is refused too, per 100-byte unit per channel.
    let (code, _) = map_text("akd1000", &akida_net(512, 1, &[(10, 4)]), "cnp1x1");
    assert_eq!(code, 1);
    // FullyConnected refuses 3-bit weights.
    let (code, v) = map_text("akd1000", &akida_net(4, 3, &[(10, 3)]), "fc3bit");
    assert_eq!(code, 1);
    assert!(v["violations"]
        .as_array()
        .unwrap()
        .iter()
        .any(|x| x["constraint"] == "weight_bits"));
}

#[test]
fn akida_fc_weights_leave_fnp3_where_the_vendor_says() {
    // 16x16x4 = 1024 inputs: 54 units of 4-bit weights stay on an FNP3, 55 go to an FNP2.
    let (code, v) = map_text("akd1000", &akida_net(4, 3, &[(54, 4)]), "fnp54");
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["layers"][2]["np_types"], serde_json::json!(["fnp3"]));
    let (code, v) = map_text("akd1000", &akida_net(4, 3, &[(55, 4)]), "fnp55");
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["layers"][2]["np_types"], serde_json::json!(["fnp2"]));
}

/// A first layer reading 16 channels: host-written input takes it (the core's layer limit),
/// the chip's DVS (2 polarity channels) does not, under the stable name `input_channels`.
#[test]
fn input_source_host_takes_many_channels_dvs_two() {
    let dir = crate::common::tempdir("input-source");
    let model = crate::common::write(
        &dir,
        "c16.toml",
        r#"schema_version = 1
name = "c16"
[input]
shape = [16, 32, 32]
[weights]
seed = 3
[[layer]]
name = "conv1"
kind = "conv2d"
out_channels = 8
kernel = 3
stride = 2
neuron = { kind = "if", threshold = 1.0, reset = "subtract", min_v = -1.0 }
quant = { weight_bits = 8, signed = true }
"#,
    );
    let m = model.to_str().unwrap();
    for extra in [&[][..], &["--input-source", "host"][..]] {
        let (code, v) = map_json("speck2f", m, extra);
        assert_eq!(code, 0, "{v}");
        assert_eq!(v["ok"], true);
        assert_eq!(v["input_source"], "host");
    }
    let (code, v) = map_json("speck2f", m, &["--input-source", "dvs"]);
    assert_eq!(code, 1, "{v}");
    assert_eq!(v["input_source"], "dvs");
    let viol = v["violations"].as_array().unwrap();
    assert_eq!(viol.len(), 1, "{viol:?}");
    assert_eq!(viol[0]["constraint"], "input_channels");
    assert_eq!(viol[0]["needed"].as_f64(), Some(16.0));
    assert_eq!(viol[0]["limit"].as_f64(), Some(2.0));
    // Two channels (the DVS's polarities) map from either source.
    let two = crate::common::write(
        &dir,
        "c2.toml",
        &std::fs::read_to_string(&model)
            .unwrap()
            .replace("shape = [16, 32, 32]", "shape = [2, 32, 32]")
            .replace("\"c16\"", "\"c2\""),
    );
    let (code, _) = map_json("speck2f", two.to_str().unwrap(), &["--input-source", "dvs"]);
    assert_eq!(code, 0);
}
