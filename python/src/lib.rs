//! `neurochip._native`: the library calls behind the command line, for the Python package.
//!
//! Reports cross as the same JSON the CLI prints (one serialiser, so the two cannot drift);
//! per-step traces cross as raw little-endian buffers that the Python side wraps as numpy
//! arrays without a copy. Every error is a `NeurochipError` carrying the CLI's message.

use std::path::{Path, PathBuf};

use neurochip::engine::DynapRule;
use neurochip::experiment::{self, FrameCut, SimOptions, Trace};
use neurochip::map::{AkidaMode, MapOptions};
use neurochip::trace::framing::Tracker;
use neurochip::trace::OpenOptions;
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

create_exception!(
    _native,
    NeurochipError,
    PyException,
    "A usage, configuration or input error (the CLI's exit code 2)."
);

/// The CLI's message: the error, then each cause on its own line.
fn err(e: anyhow::Error) -> PyErr {
    let mut msg = e.to_string();
    for cause in e.chain().skip(1) {
        msg += &format!("\n  caused by: {cause}");
    }
    NeurochipError::new_err(msg)
}

fn json<T: serde::Serialize>(v: &T) -> PyResult<String> {
    serde_json::to_string(v).map_err(|e| err(e.into()))
}

fn akida_mode(s: &str) -> PyResult<AkidaMode> {
    match s {
        "minimal" => Ok(AkidaMode::Minimal),
        "all-nps" | "all_nps" => Ok(AkidaMode::AllNps),
        _ => Err(NeurochipError::new_err(format!(
            "akida_mode `{s}`: use minimal or all-nps"
        ))),
    }
}

/// The shipped chips as JSON (what `neurochip chips --json` prints).
#[pyfunction]
fn chips() -> PyResult<String> {
    let rows = neurochip::chip::list_shipped()
        .iter()
        .map(|name| experiment::load_chip(name).map(|c| experiment::chip_summary(&c)))
        .collect::<anyhow::Result<Vec<_>>>()
        .map_err(err)?;
    json(&rows)
}

/// Maps a model onto a chip: `(ok, placement JSON)` (what `neurochip map --json` prints).
#[pyfunction]
#[pyo3(signature = (chip, model, akida_mode = "all-nps", dt = None))]
fn map(
    py: Python<'_>,
    chip: &str,
    model: &str,
    akida_mode: &str,
    dt: Option<f64>,
) -> PyResult<(bool, String)> {
    let opts = MapOptions {
        akida_mode: self::akida_mode(akida_mode)?,
        ..MapOptions::default()
    };
    let chip = experiment::load_chip(chip).map_err(err)?;
    // As `map`: NIR time constants in seconds load without `dt` (resources do not depend
    // on the decays), the nodes left undetermined named in the report.
    let (net, und) =
        experiment::load_model_resources(Path::new(model), check_dt(dt)?).map_err(err)?;
    let p = py.detach(|| neurochip::map::map(&chip, &net, &opts));
    let v = experiment::map_report(&chip, &p, dt, &und).map_err(|e| err(e.into()))?;
    Ok((p.ok, json(&v)?))
}

/// `--dt`'s check: a positive, finite number of seconds.
fn check_dt(dt: Option<f64>) -> PyResult<Option<f64>> {
    match dt {
        Some(d) if !(d.is_finite() && d > 0.0) => Err(NeurochipError::new_err(format!(
            "dt must be a positive number of seconds, not {d}"
        ))),
        _ => Ok(dt),
    }
}

/// One per-step trace array: (inference, layer, field, bytes, shape, numpy dtype).
type TraceArray<'py> = (
    usize,
    String,
    String,
    Bound<'py, PyBytes>,
    Vec<usize>,
    &'static str,
);

/// Maps, then simulates: `(ok, JSON, traces)`. `ok` false means the chip rejects the
/// network and the JSON is the placement; otherwise it is `run --json`'s report with the
/// per-step traces taken out and returned as arrays.
///
/// Input: `path` (a `.npy` or a recording) or `values` (float64 bytes, C order) with
/// `dims`, the array's shape.
#[pyfunction]
#[pyo3(signature = (chip, model, path = None, values = None, dims = None, gt = None,
    frames = None, steps = None, input_steps = false, trace = false, trace_layers = None,
    rule = "chip", akida_mode = "all-nps", seed = 0, dt = None))]
#[allow(clippy::too_many_arguments)]
fn run<'py>(
    py: Python<'py>,
    chip: &str,
    model: &str,
    path: Option<PathBuf>,
    values: Option<&[u8]>,
    dims: Option<Vec<usize>>,
    gt: Option<PathBuf>,
    frames: Option<usize>,
    steps: Option<usize>,
    input_steps: bool,
    trace: bool,
    trace_layers: Option<Vec<String>>,
    rule: &str,
    akida_mode: &str,
    seed: u64,
    dt: Option<f64>,
) -> PyResult<(bool, String, Vec<TraceArray<'py>>, f64)> {
    // The library's share of the call (what the CLI's `run` also does: load, frame,
    // simulate), so that the package's own overhead can be measured (python/bench_overhead.py).
    let clock = std::time::Instant::now();
    let chip = experiment::load_chip(chip).map_err(err)?;
    let net = experiment::load_model_dt(Path::new(model), check_dt(dt)?).map_err(err)?;
    let mut library_s = clock.elapsed().as_secs_f64();
    if frames == Some(0) {
        return Err(NeurochipError::new_err("frames must be at least 1"));
    }
    let rule = match rule {
        "chip" => DynapRule::Chip,
        "sinabs" => DynapRule::Sinabs,
        _ => {
            return Err(NeurochipError::new_err(format!(
                "rule `{rule}`: use chip or sinabs"
            )))
        }
    };
    let opts = SimOptions {
        steps,
        rule,
        akida_mode: self::akida_mode(akida_mode)?,
        seed,
        input_steps,
        trace: match (trace_layers, trace) {
            (Some(names), _) => Trace::Layers(names),
            (None, true) => Trace::All,
            (None, false) => Trace::Off,
        },
        ..SimOptions::default()
    };
    let (inputs, truth) = match (path, values, dims) {
        (Some(p), None, None) => {
            let clock = std::time::Instant::now();
            let gt = experiment::default_gt(&p, &gt);
            let load = if input_steps {
                experiment::load_step_inputs
            } else {
                experiment::load_inputs
            };
            let frames = frames.unwrap_or_else(|| experiment::default_frames(&p));
            let inputs = load(&p, gt.as_deref(), frames, net.input).map_err(err)?;
            let truth = gt
                .as_deref()
                .map(experiment::load_truth)
                .transpose()
                .map_err(err)?;
            library_s += clock.elapsed().as_secs_f64();
            (inputs, truth)
        }
        (None, Some(bytes), Some(dims)) => {
            let values: Vec<f64> = bytes
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap_or_default()))
                .collect();
            let clock = std::time::Instant::now();
            let inputs = experiment::inputs_from_values(&values, &dims, net.input)
                .map_err(|e| NeurochipError::new_err(format!("input array: {e}")))?;
            library_s += clock.elapsed().as_secs_f64();
            (inputs, None)
        }
        _ => return Err(NeurochipError::new_err("give an input path or an array")),
    };
    let clock = std::time::Instant::now();
    let sim = py
        .detach(|| experiment::simulate(&chip, &net, &inputs, truth.as_ref(), &opts))
        .map_err(err)?;
    library_s += clock.elapsed().as_secs_f64();
    let Some(mut report) = sim.report else {
        return Ok((false, json(&sim.placement)?, Vec::new(), library_s));
    };
    let mut arrays = Vec::new();
    for inf in &mut report.inferences {
        for layer in &mut inf.layers {
            let Some(t) = layer.trace.take() else {
                continue;
            };
            let mut put = |field: &str, bytes: Vec<u8>, shape: Vec<usize>, dtype| {
                arrays.push((
                    inf.index,
                    layer.name.clone(),
                    field.to_string(),
                    PyBytes::new(py, &bytes),
                    shape,
                    dtype,
                ));
            };
            let rows = |w: usize| vec![t.steps, w];
            if !t.spikes.is_empty() {
                put(
                    "spikes",
                    le(&t.spikes, u32::to_le_bytes),
                    rows(t.neurons),
                    "<u4",
                );
            }
            put("v", le(&t.v, i64::to_le_bytes), rows(t.neurons), "<i8");
            if !t.u.is_empty() {
                put("u", le(&t.u, i64::to_le_bytes), rows(t.neurons), "<i8");
            }
            put(
                "synops",
                le(&t.synops, u64::to_le_bytes),
                vec![t.steps],
                "<u8",
            );
            put(
                "events_out",
                le(&t.events_out, i64::to_le_bytes),
                rows(t.outputs),
                "<i8",
            );
        }
    }
    let mut v = serde_json::to_value(&report).map_err(|e| err(e.into()))?;
    v["dt_s"] = serde_json::json!(dt);
    v["placement"] = serde_json::to_value(&sim.placement).map_err(|e| err(e.into()))?;
    v["detection"] = serde_json::to_value(&sim.detection).map_err(|e| err(e.into()))?;
    Ok((true, json(&v)?, arrays, library_s))
}

/// Little-endian bytes of a buffer.
fn le<T: Copy, const N: usize>(xs: &[T], f: fn(T) -> [u8; N]) -> Vec<u8> {
    xs.iter().flat_map(|&x| f(x)).collect()
}

/// Summary of a recording as JSON (what `neurochip trace info --json` prints).
#[pyfunction]
#[pyo3(signature = (path, lenient = false))]
fn trace_info(py: Python<'_>, path: PathBuf, lenient: bool) -> PyResult<String> {
    let opts = OpenOptions {
        lenient,
        ..OpenOptions::default()
    };
    let s = py
        .detach(|| neurochip::trace::summarize(&path, &opts))
        .map_err(|e| err(e.into()))?;
    json(&s)
}

/// A recording cut into binary ROI frames: `(bytes, frames, size, t_start_us, x0, y0)`,
/// the bytes `frames x size x size` uint8 (what `neurochip trace frames` writes).
#[pyfunction]
#[pyo3(signature = (path, size = 64, window_us = 1000, follow = "centroid", start = None,
    max_frames = None, lenient = false))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn frames<'py>(
    py: Python<'py>,
    path: PathBuf,
    size: u16,
    window_us: u64,
    follow: &str,
    start: Option<(f32, f32)>,
    max_frames: Option<usize>,
    lenient: bool,
) -> PyResult<(
    Bound<'py, PyBytes>,
    usize,
    u16,
    Vec<u64>,
    Vec<u16>,
    Vec<u16>,
)> {
    let tracker = match follow {
        "centroid" => Tracker::Centroid,
        "fixed" => Tracker::Fixed,
        s if s.starts_with("gt:") => Tracker::from_gt_csv(Path::new(&s[3..]))
            .map_err(|e| err(anyhow::anyhow!("cannot read ground truth {}: {e}", &s[3..])))?,
        s => {
            return Err(NeurochipError::new_err(format!(
                "follow `{s}`: use centroid, fixed or gt:FILE"
            )))
        }
    };
    let cut = FrameCut {
        window_us,
        size,
        start,
        tracker,
        max_frames,
    };
    let open = OpenOptions {
        lenient,
        ..OpenOptions::default()
    };
    let fs = py
        .detach(|| experiment::read_frames(&path, &open, &cut))
        .map_err(err)?;
    let bytes: Vec<u8> = fs.iter().flat_map(|f| f.pixels.iter().copied()).collect();
    Ok((
        PyBytes::new(py, &bytes),
        fs.len(),
        size,
        fs.iter().map(|f| f.t_start_us).collect(),
        fs.iter().map(|f| f.roi.x0).collect(),
        fs.iter().map(|f| f.roi.y0).collect(),
    ))
}

/// The library's version, as reports give it.
#[pyfunction]
fn version() -> &'static str {
    env!("CARGO_PKG_VERSION")
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("NeurochipError", m.py().get_type::<NeurochipError>())?;
    m.add_function(wrap_pyfunction!(chips, m)?)?;
    m.add_function(wrap_pyfunction!(map, m)?)?;
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(trace_info, m)?)?;
    m.add_function(wrap_pyfunction!(frames, m)?)?;
    m.add_function(wrap_pyfunction!(version, m)?)?;
    Ok(())
}
