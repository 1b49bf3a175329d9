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
        "ball-dynapcnn on speck2f: maps",
        "ball-akida on akd1000 (mode all-nps): maps",
        "ball-loihi2 on loihi2: maps",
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
