//! Weights: read from `.npz` archives or a folder of `.npy` files, or drawn from a seeded
//! RNG for what-if mapping.
//!
//! Array names follow PyTorch's `state_dict`: `<layer>.weight` and `<layer>.bias`. Any
//! numeric dtype is accepted and converted to `f32`; NaN and infinities are rejected with
//! the array name and element index, since one NaN silently poisons every potential
//! downstream.

use std::path::{Path, PathBuf};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Layer, ModelError, Op, Tensor};

/// Expected weight shape of a layer (PyTorch layout).
pub fn weight_shape(layer: &Layer) -> Option<Vec<usize>> {
    match &layer.op {
        Op::Conv2d(c) => Some(vec![
            c.out_channels,
            layer.in_shape.c / c.groups,
            c.kernel[0],
            c.kernel[1],
        ]),
        Op::Linear(l) => Some(vec![l.out_features, layer.in_shape.len()]),
        _ => None,
    }
}

fn has_bias(layer: &Layer) -> bool {
    match &layer.op {
        Op::Conv2d(c) => c.bias,
        Op::Linear(l) => l.bias,
        _ => false,
    }
}

/// Where arrays come from.
enum Source {
    Npz(zip::ZipArchive<std::io::BufReader<std::fs::File>>, PathBuf),
    Dir(PathBuf),
}

fn werr(file: &Path, reason: impl Into<String>) -> ModelError {
    ModelError::Weights {
        file: file.to_path_buf(),
        reason: reason.into(),
    }
}

/// Converts an `.npy` stream to `f32` values, keeping its shape.
fn read_npy<R: std::io::Read>(
    file: &Path,
    name: &str,
    npy: npyz::NpyFile<R>,
) -> Result<Tensor, ModelError> {
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let n: u64 = npy.shape().iter().product();
    if n > (1 << 31) {
        return Err(werr(file, format!("array `{name}` claims {n} elements")));
    }
    let dtype = npy.dtype();
    let fortran = npy.order() == npyz::Order::Fortran;
    let bad = |e: std::io::Error| werr(file, format!("array `{name}`: {e}"));
    let npyz::DType::Plain(ts) = &dtype else {
        return Err(werr(
            file,
            format!("array `{name}` has a structured dtype, expected numbers"),
        ));
    };
    let data: Vec<f32> = match (ts.type_char(), ts.size_field()) {
        (npyz::TypeChar::Float, 4) => npy.into_vec::<f32>().map_err(bad)?,
        (npyz::TypeChar::Float, 8) => npy
            .into_vec::<f64>()
            .map_err(bad)?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        (npyz::TypeChar::Int, 1) => npy
            .into_vec::<i8>()
            .map_err(bad)?
            .into_iter()
            .map(f32::from)
            .collect(),
        (npyz::TypeChar::Int, 2) => npy
            .into_vec::<i16>()
            .map_err(bad)?
            .into_iter()
            .map(f32::from)
            .collect(),
        (npyz::TypeChar::Int, 4) => npy
            .into_vec::<i32>()
            .map_err(bad)?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        (npyz::TypeChar::Int, 8) => npy
            .into_vec::<i64>()
            .map_err(bad)?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        (npyz::TypeChar::Uint, 1) => npy
            .into_vec::<u8>()
            .map_err(bad)?
            .into_iter()
            .map(f32::from)
            .collect(),
        (npyz::TypeChar::Uint, 2) => npy
            .into_vec::<u16>()
            .map_err(bad)?
            .into_iter()
            .map(f32::from)
            .collect(),
        (npyz::TypeChar::Bool, _) => npy
            .into_vec::<bool>()
            .map_err(bad)?
            .into_iter()
            .map(|b| b as u8 as f32)
            .collect(),
        _ => {
            return Err(werr(
                file,
                format!("array `{name}` has unsupported dtype {}", ts),
            ))
        }
    };
    if data.len() as u64 != n {
        return Err(werr(
            file,
            format!("array `{name}` is truncated: {} of {n} values", data.len()),
        ));
    }
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(werr(
            file,
            format!(
                "array `{name}` holds a non-finite value ({}) at flat index {i}",
                data[i]
            ),
        ));
    }
    let data = if fortran {
        fortran_to_c(&data, &shape)
    } else {
        data
    };
    Ok(Tensor { shape, data })
}

/// Reorders the values of an array stored in Fortran (column-major) order, as a `.npy`
/// header's `fortran_order: True` says, into C (row-major) order over the same `shape`.
pub fn fortran_to_c<T: Copy>(data: &[T], shape: &[usize]) -> Vec<T> {
    let n: usize = shape.iter().product();
    if shape.len() < 2 || n == 0 {
        return data.to_vec();
    }
    // Fortran strides: the first dimension varies fastest.
    let mut stride = vec![1usize; shape.len()];
    for d in 1..shape.len() {
        stride[d] = stride[d - 1] * shape[d - 1];
    }
    let mut idx = vec![0usize; shape.len()];
    let mut out = Vec::with_capacity(n);
    let mut off = 0usize;
    for _ in 0..n {
        out.push(data[off]);
        // Advance the C-order multi-index (last dimension fastest).
        for d in (0..shape.len()).rev() {
            idx[d] += 1;
            off += stride[d];
            if idx[d] < shape[d] {
                break;
            }
            off -= stride[d] * shape[d];
            idx[d] = 0;
        }
    }
    out
}

impl Source {
    fn open(path: &Path) -> Result<Source, ModelError> {
        if path.is_dir() {
            return Ok(Source::Dir(path.to_path_buf()));
        }
        let open =
            |e: &dyn std::fmt::Display| werr(path, format!("cannot open weight archive: {e}"));
        let f = std::fs::File::open(path).map_err(|e| open(&e))?;
        let npz = zip::ZipArchive::new(std::io::BufReader::new(f)).map_err(|e| open(&e))?;
        Ok(Source::Npz(npz, path.to_path_buf()))
    }

    fn get(&mut self, name: &str) -> Result<Option<Tensor>, ModelError> {
        match self {
            Source::Npz(npz, file) => {
                let entry = match npz.by_name(&npyz::npz::file_name_from_array_name(name)) {
                    Ok(entry) => entry,
                    Err(zip::result::ZipError::FileNotFound) => return Ok(None),
                    Err(e) => return Err(werr(file, format!("array `{name}`: {e}"))),
                };
                // Inflated whole first, then parsed from memory: read element by element
                // through the deflate stream, a Loihi ball model's 800 k weights were most
                // of what `run` spends before its first frame (issue 15). The declared size
                // only sizes the buffer (capped: a corrupt header cannot claim memory).
                let mut entry = entry;
                let mut bytes = Vec::with_capacity(entry.size().min(1 << 26) as usize);
                std::io::Read::read_to_end(&mut entry, &mut bytes)
                    .map_err(|e| werr(file, format!("array `{name}`: {e}")))?;
                let npy = npyz::NpyFile::new(&bytes[..])
                    .map_err(|e| werr(file, format!("array `{name}`: {e}")))?;
                read_npy(file, name, npy).map(Some)
            }
            Source::Dir(dir) => {
                let p = dir.join(format!("{name}.npy"));
                if !p.exists() {
                    return Ok(None);
                }
                let f = std::fs::File::open(&p).map_err(|e| werr(&p, e.to_string()))?;
                let npy = npyz::NpyFile::new(std::io::BufReader::new(f))
                    .map_err(|e| werr(&p, format!("not a valid .npy file: {e}")))?;
                read_npy(&p, name, npy).map(Some)
            }
        }
    }
}

/// Seed used when a model gives neither a weight file nor a seed.
pub const DEFAULT_SEED: u64 = 0;

/// Random weights, uniform in +-1/sqrt(fan_in) (PyTorch's default init), from a ChaCha8
/// stream that depends only on the seed and the layer's position. Layers so drawn are
/// marked [`Layer::drawn`]: chips with integer weights (Akida, Loihi) rescale them onto
/// their own integer range, where this bound would round to zero (see `neuron::HwNet`).
pub fn random_tensor(
    seed: u64,
    layer_index: usize,
    what: u64,
    shape: &[usize],
    fan_in: usize,
) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((layer_index as u64) << 32) ^ (what << 60));
    let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
    let n = shape.iter().product();
    let data = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
    Tensor {
        shape: shape.to_vec(),
        data,
    }
}

/// Attaches weights and biases to every weight layer. Returns the seed used for random
/// values, if any were drawn.
pub fn attach(
    model_file: &Path,
    file: Option<&Path>,
    seed: Option<u64>,
    layers: &mut [Layer],
) -> Result<Option<u64>, ModelError> {
    let mut source = match file {
        Some(f) => Some(Source::open(f)?),
        None => None,
    };
    let seed_used = seed.or(if file.is_none() {
        Some(DEFAULT_SEED)
    } else {
        None
    });
    let mut drew = false;
    for (i, layer) in layers.iter_mut().enumerate() {
        let Some(shape) = weight_shape(layer) else {
            continue;
        };
        let fan_in: usize = shape[1..].iter().product();
        let wname = format!("{}.weight", layer.name);
        let bname = format!("{}.bias", layer.name);
        let from_file = match source.as_mut() {
            Some(s) => s.get(&wname)?,
            None => None,
        };
        let weight = match (from_file, seed_used) {
            (Some(t), _) => {
                let numel: usize = t.shape.iter().product();
                let want: usize = shape.iter().product();
                if t.shape != shape && !(numel == want && t.shape.len() != shape.len()) {
                    return Err(werr(
                        file.unwrap_or(model_file),
                        format!(
                            "array `{wname}` has shape {:?}, layer `{}` needs {:?}",
                            t.shape, layer.name, shape
                        ),
                    ));
                }
                Tensor {
                    shape: shape.clone(),
                    data: t.data,
                }
            }
            (None, Some(s)) => {
                drew = true;
                layer.drawn = true;
                random_tensor(s, i, 0, &shape, fan_in)
            }
            (None, None) => {
                return Err(werr(
                    file.unwrap_or(model_file),
                    format!(
                        "array `{wname}` is missing and the model gives no seed for random weights"
                    ),
                ))
            }
        };
        layer.weight = Some(weight);
        if has_bias(layer) {
            let from_file = match source.as_mut() {
                Some(s) => s.get(&bname)?,
                None => None,
            };
            let bias = match (from_file, seed_used) {
                (Some(t), _) => {
                    if t.data.len() != shape[0] {
                        return Err(werr(
                            file.unwrap_or(model_file),
                            format!(
                                "array `{bname}` has {} values, layer `{}` needs {}",
                                t.data.len(),
                                layer.name,
                                shape[0]
                            ),
                        ));
                    }
                    t.data
                }
                (None, Some(s)) => {
                    drew = true;
                    random_tensor(s, i, 1, &[shape[0]], fan_in).data
                }
                (None, None) => {
                    return Err(werr(
                        file.unwrap_or(model_file),
                        format!("array `{bname}` is missing"),
                    ))
                }
            };
            layer.bias = Some(bias);
        }
    }
    Ok(if drew { seed_used } else { None })
}

#[cfg(test)]
mod tests {
    use super::fortran_to_c;

    #[test]
    fn fortran_order_is_transposed_back() {
        // A 2x3 matrix [[0, 1, 2], [3, 4, 5]] stored column-major: 0 3 1 4 2 5.
        assert_eq!(
            fortran_to_c(&[0, 3, 1, 4, 2, 5], &[2, 3]),
            vec![0, 1, 2, 3, 4, 5]
        );
        // 2x2x2: C index (a, b, c) -> Fortran offset a + 2b + 4c.
        let f: Vec<usize> = (0..8).collect();
        let c = fortran_to_c(&f, &[2, 2, 2]);
        assert_eq!(c, vec![0, 4, 2, 6, 1, 5, 3, 7]);
        assert_eq!(fortran_to_c(&[1, 2, 3], &[3]), vec![1, 2, 3]);
    }
}
