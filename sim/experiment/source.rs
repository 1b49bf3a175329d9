//! Frames produced as the engine consumes them (issue 15): a `.npy` read a frame at a time
//! (integers, never a float per pixel unless the file holds floats), or a recording cut
//! into windows a read batch at a time. [`FrameSource::next_batch`] gives the next frames;
//! draining it gives exactly the frames the whole-input loaders always gave (they drain
//! it), so a streamed run and a held one see the same inputs.

use std::collections::VecDeque;
use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::Context;

use super::{load_truth, Input};
use crate::engine::Frame;
use crate::map::InputSource;
use crate::model::Shape;
use crate::trace::framing::{self, Framer, FramerConfig, Tracker};
use crate::trace::truth::GroundTruth;
use crate::trace::{Event, OpenOptions, Reader};

/// Events pushed into a framer at a time: a frame source stops between two of these when
/// it holds enough frames, so that a sparse recording (one event a window) never holds a
/// whole read batch of frames.
const SLICE: usize = 4096;

/// Where a run's frames come from, a batch at a time.
pub struct FrameSource {
    kind: Kind,
    /// Frames given so far.
    given: usize,
    /// The input, for messages.
    path: PathBuf,
}

enum Kind {
    Npy(NpyFrames),
    Roi(Box<RoiFrames>),
    Polarity(Box<PolarityFrames>),
    /// Frames read whole (a Fortran-order `.npy`, whose frames are not contiguous).
    Held(std::vec::IntoIter<Input>),
}

impl FrameSource {
    /// Opens `input` as [`super::load_inputs_from`] reads it: at most `max_frames` frames
    /// of `shape` from `source`. Header and layout errors come here; data errors come from
    /// the [`Self::next_batch`] that reaches them.
    pub fn open(
        input: &Path,
        gt: Option<&Path>,
        max_frames: usize,
        shape: Shape,
        source: InputSource,
        dvs_pool: usize,
    ) -> anyhow::Result<FrameSource> {
        Self::open_as(input, gt, max_frames, shape, false, source, dvs_pool)
    }

    /// Opens `input` as [`super::load_step_inputs`] reads it: the `steps` consecutive
    /// windows of one inference.
    pub fn open_steps(
        input: &Path,
        gt: Option<&Path>,
        steps: usize,
        shape: Shape,
        source: InputSource,
        dvs_pool: usize,
    ) -> anyhow::Result<FrameSource> {
        Self::open_as(input, gt, steps, shape, true, source, dvs_pool)
    }

    pub(super) fn open_as(
        input: &Path,
        gt: Option<&Path>,
        max_frames: usize,
        shape: Shape,
        consecutive: bool,
        source: InputSource,
        dvs_pool: usize,
    ) -> anyhow::Result<FrameSource> {
        let path = super::resolve_path(input);
        let is_npy = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
        let kind = if is_npy {
            // `--frames` applies to a sequence as to a recording: its first `max_frames`.
            NpyFrames::open(&path, shape, max_frames.max(1))?
        } else if source == InputSource::Dvs || shape.c == 2 {
            Kind::Polarity(Box::new(PolarityFrames::open(
                &path,
                gt,
                max_frames,
                shape,
                consecutive,
                (source, dvs_pool),
            )?))
        } else {
            Kind::Roi(Box::new(RoiFrames::open(
                &path,
                gt,
                max_frames,
                shape,
                consecutive,
            )?))
        };
        Ok(FrameSource {
            kind,
            given: 0,
            path,
        })
    }

    /// The ground truth a recording's frames follow, as read when the source was opened
    /// (`None` for a `.npy` sequence, which reads none, or without one), so that a caller
    /// scoring against the same file need not read it again.
    pub fn truth(&self) -> Option<&GroundTruth> {
        match &self.kind {
            Kind::Roi(r) => r.truth.as_ref(),
            Kind::Polarity(p) => p.truth.as_ref(),
            Kind::Npy(_) | Kind::Held(_) => None,
        }
    }

    /// Appends up to about `want` next frames to `out` (a recording may give a few more)
    /// and returns how many; 0 at the end. A recording that gave no frame at all is an
    /// error.
    pub fn next_batch(&mut self, want: usize, out: &mut Vec<Input>) -> anyhow::Result<usize> {
        let before = out.len();
        match &mut self.kind {
            Kind::Npy(n) => n.next_batch(want.max(1), out)?,
            Kind::Roi(r) => r.next_batch(want.max(1), out)?,
            Kind::Polarity(p) => p.next_batch(want.max(1), out)?,
            Kind::Held(h) => out.extend(h.by_ref().take(want.max(1))),
        }
        let n = out.len() - before;
        self.given += n;
        let recording = matches!(self.kind, Kind::Roi(_) | Kind::Polarity(_));
        anyhow::ensure!(
            !(n == 0 && self.given == 0 && recording),
            "{}: no event fell into any frame",
            self.path.display()
        );
        Ok(n)
    }

    /// Every remaining frame.
    pub fn drain(mut self) -> anyhow::Result<Vec<Input>> {
        let mut out = Vec::new();
        while self.next_batch(1 << 12, &mut out)? > 0 {}
        Ok(out)
    }
}

/// The element types a `.npy` may hold, and how each becomes an event count.
#[derive(Clone, Copy, PartialEq)]
enum Elem {
    Bool,
    U8,
    I32,
    I64,
    F32,
    F64,
}

impl Elem {
    fn size(self) -> usize {
        match self {
            Elem::Bool | Elem::U8 => 1,
            Elem::I32 | Elem::F32 => 4,
            Elem::I64 | Elem::F64 => 8,
        }
    }
}

/// A C-order `.npy` read one frame at a time into integer counts.
struct NpyFrames {
    path: PathBuf,
    data: Box<dyn Read + Send>,
    elem: Elem,
    big_endian: bool,
    shape: Shape,
    /// Frames left to read.
    left: usize,
    /// Flat index of the next value, for messages.
    at: usize,
    bytes: Vec<u8>,
}

impl NpyFrames {
    fn open(path: &Path, shape: Shape, max_frames: usize) -> anyhow::Result<Kind> {
        let f =
            std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
        let npy = npyz::NpyFile::new(std::io::BufReader::with_capacity(1 << 16, f))
            .with_context(|| format!("{}: not a valid .npy file", path.display()))?;
        let dims: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
        // The layout is checked before the data is read: a wrong shape is a clear error
        // even for a file too large to hold.
        let (n, _) = super::frame_layout(&dims, shape)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        use npyz::TypeChar as T;
        let elem = match npy.dtype() {
            npyz::DType::Plain(t) => match (t.type_char(), t.size_field()) {
                (T::Float, 4) => Some(Elem::F32),
                (T::Float, 8) => Some(Elem::F64),
                (T::Bool, _) => Some(Elem::Bool),
                (T::Uint, 1) => Some(Elem::U8),
                (T::Int, 8) => Some(Elem::I64),
                (T::Int, 4) => Some(Elem::I32),
                _ => None,
            }
            .map(|e| (e, t.endianness() == npyz::Endianness::Big)),
            _ => None,
        };
        let Some((elem, big_endian)) = elem else {
            anyhow::bail!(
                "{}: unsupported dtype {:?} (use bool, uint8, int32/64 or float)",
                path.display(),
                npy.dtype()
            );
        };
        if npy.order() == npyz::Order::Fortran {
            // Column-major: a frame's values are spread over the whole file.
            let mut v = super::load_npy(path, shape)?;
            v.truncate(max_frames);
            return Ok(Kind::Held(v.into_iter()));
        }
        Ok(Kind::Npy(NpyFrames {
            path: path.to_path_buf(),
            data: Box::new(npy.into_inner()),
            elem,
            big_endian,
            shape,
            left: n.min(max_frames),
            at: 0,
            bytes: Vec::new(),
        }))
    }

    fn next_batch(&mut self, want: usize, out: &mut Vec<Input>) -> anyhow::Result<()> {
        let len = self.shape.len();
        for _ in 0..want.min(self.left) {
            self.bytes.resize(len * self.elem.size(), 0);
            self.data
                .read_exact(&mut self.bytes)
                .with_context(|| format!("{}: truncated or corrupt data", self.path.display()))?;
            let data = self.values()?;
            self.at += len;
            self.left -= 1;
            out.push(Input {
                frame: Frame::new(self.shape, data)?,
                origin: None,
                t_start_us: None,
                scale: 1,
            });
        }
        Ok(())
    }

    /// The frame in `bytes` as counts: what the whole-file loader gives (a value rounded,
    /// clamped to `u32`; a negative or non-finite one, or a bool byte other than 0 and 1,
    /// is an error naming its flat index).
    fn values(&self) -> anyhow::Result<Vec<u32>> {
        let bad = |i: usize, v: f64| {
            anyhow::anyhow!(
                "{}: value {v} at flat index {} is not a non-negative event count",
                self.path.display(),
                self.at + i
            )
        };
        let b = &self.bytes;
        let be = self.big_endian;
        macro_rules! words {
            ($t:ty, $n:expr) => {
                b.chunks_exact($n).map(|c| {
                    let a: [u8; $n] = c.try_into().expect("element bytes");
                    if be {
                        <$t>::from_be_bytes(a)
                    } else {
                        <$t>::from_le_bytes(a)
                    }
                })
            };
        }
        let float = |(i, v): (usize, f64)| -> anyhow::Result<u32> {
            if !v.is_finite() || v < 0.0 {
                return Err(bad(i, v));
            }
            Ok(v.round().min(u32::MAX as f64) as u32)
        };
        Ok(match self.elem {
            Elem::U8 => b.iter().map(|&v| u32::from(v)).collect(),
            Elem::Bool => {
                if let Some(i) = b.iter().position(|&v| v > 1) {
                    anyhow::bail!(
                        "{}: byte {} at flat index {} is not a bool",
                        self.path.display(),
                        b[i],
                        self.at + i
                    );
                }
                b.iter().map(|&v| u32::from(v)).collect()
            }
            Elem::I32 => words!(i32, 4)
                .enumerate()
                .map(|(i, v)| u32::try_from(v).map_err(|_| bad(i, f64::from(v))))
                .collect::<anyhow::Result<_>>()?,
            Elem::I64 => words!(i64, 8)
                .enumerate()
                .map(|(i, v)| {
                    if v < 0 {
                        Err(bad(i, v as f64))
                    } else {
                        Ok(v.min(i64::from(u32::MAX)) as u32)
                    }
                })
                .collect::<anyhow::Result<_>>()?,
            Elem::F32 => words!(f32, 4)
                .map(f64::from)
                .enumerate()
                .map(float)
                .collect::<anyhow::Result<_>>()?,
            Elem::F64 => words!(f64, 8)
                .enumerate()
                .map(float)
                .collect::<anyhow::Result<_>>()?,
        })
    }
}

/// The recording's geometry, or an error naming it.
fn geometry(r: &Reader, path: &Path) -> anyhow::Result<crate::trace::Geometry> {
    r.geometry().ok_or_else(|| {
        anyhow::anyhow!(
            "{}: the recording does not state its geometry",
            path.display()
        )
    })
}

/// Host input of a one-channel model: the paper's binary 1 ms ROI frames.
struct RoiFrames {
    reader: Reader,
    framer: Framer,
    tracker: Tracker,
    truth: Option<GroundTruth>,
    shape: Shape,
    max_frames: usize,
    consecutive: bool,
    /// Frames taken so far.
    taken: usize,
    ready: VecDeque<Input>,
    batch: Vec<Event>,
    /// Events of `batch` pushed into the framer.
    pos: usize,
    /// No more events are read (the end, or enough windows); the framer is flushed.
    stopped: bool,
    finished: bool,
}

impl RoiFrames {
    fn open(
        path: &Path,
        gt: Option<&Path>,
        max_frames: usize,
        shape: Shape,
        consecutive: bool,
    ) -> anyhow::Result<RoiFrames> {
        let reader = Reader::open(path, &OpenOptions::default())
            .with_context(|| format!("cannot read {}", path.display()))?;
        let g = geometry(&reader, path)?;
        anyhow::ensure!(
            shape.h == shape.w && shape.c == 1,
            "the model's input {shape} is not a square single-channel frame"
        );
        // Read once: the ROI follows the same rows the answers are scored against.
        let truth = gt
            .map(|p| {
                load_truth(p).with_context(|| format!("cannot read ground truth {}", p.display()))
            })
            .transpose()?;
        let tracker = truth
            .as_ref()
            .map_or(Tracker::Centroid, Tracker::from_truth);
        let start = truth
            .as_ref()
            .and_then(|t| t.first_visible())
            .map(|(x, y)| (x as f32, y as f32))
            .unwrap_or((g.width as f32 / 2.0, g.height as f32 / 2.0));
        let cfg = FramerConfig {
            window_us: 1000,
            size: shape.h as u16,
            geometry: g,
            start_center: start,
            t_start_us: None,
        };
        Ok(RoiFrames {
            reader,
            framer: Framer::new(cfg),
            tracker,
            truth,
            shape,
            max_frames,
            consecutive,
            taken: 0,
            ready: VecDeque::new(),
            batch: Vec::with_capacity(1 << 16),
            pos: 0,
            stopped: false,
            finished: false,
        })
    }

    fn next_batch(&mut self, want: usize, out: &mut Vec<Input>) -> anyhow::Result<()> {
        while self.ready.len() < want && !self.finished {
            let RoiFrames {
                framer,
                tracker,
                truth,
                shape,
                max_frames,
                consecutive,
                taken,
                ready,
                ..
            } = self;
            let (shape, max_frames, consecutive) = (*shape, *max_frames, *consecutive);
            let mut failed = None;
            // With ground truth, only windows where the ball is in view are inferences worth
            // running (the paper's test frames all show the ball).
            let mut on_frame = |f: &framing::Frame| -> Option<(f32, f32)> {
                // A pixel is set exactly when an event fell into the ROI: `events` says
                // whether any is without counting the frame's 4,096 pixels every window.
                let active = f.events > 0;
                let wanted = match truth {
                    Some(t) => active && t.at(f.t_start_us + f.window_us / 2).is_some(),
                    None => active,
                };
                let take = wanted || (consecutive && *taken > 0);
                if *taken < max_frames && take && failed.is_none() {
                    match Frame::new(shape, f.pixels.iter().map(|&p| p as u32).collect()) {
                        Ok(frame) => {
                            ready.push_back(Input {
                                frame,
                                origin: Some((f.roi.x0, f.roi.y0)),
                                t_start_us: Some(f.t_start_us),
                                scale: 1,
                            });
                            *taken += 1;
                        }
                        Err(e) => failed = Some(e),
                    }
                }
                tracker.estimate(f)
            };
            if self.stopped {
                framer.finish(&mut on_frame);
                self.finished = true;
            } else if self.pos < self.batch.len() {
                let end = (self.pos + SLICE).min(self.batch.len());
                framer.push_events(&self.batch[self.pos..end], &mut on_frame);
                self.pos = end;
                if self.pos == self.batch.len() {
                    // Checked once a read batch, as the whole-input loader always did.
                    let far = framer.frames_done() as usize > max_frames.saturating_mul(1000);
                    // Far more windows than wanted without enough active ones: stop.
                    self.stopped = far || *taken >= max_frames;
                }
            } else {
                self.batch.clear();
                self.pos = 0;
                self.stopped = self.reader.read_batch(&mut self.batch)? == 0;
            }
            if let Some(e) = failed {
                return Err(e.into());
            }
        }
        out.extend(self.ready.drain(..));
        Ok(())
    }
}

/// The polarity-aware (and DVS) recording path: see [`super::load_inputs_from`].
struct PolarityFrames {
    reader: Reader,
    truth: Option<GroundTruth>,
    shape: Shape,
    max_frames: usize,
    /// The steps of one inference: from the first wanted window on, every window is a
    /// frame, empty or not.
    consecutive: bool,
    dvs: bool,
    /// Camera pixels per frame pixel.
    scale: usize,
    /// The image the crop is taken from, in frame pixels.
    image: (usize, usize),
    data: Vec<u32>,
    events_in: usize,
    window: Option<(u64, (usize, usize))>,
    windows: usize,
    taken: usize,
    ready: VecDeque<Input>,
    batch: Vec<Event>,
    pos: usize,
    stopped: bool,
}

const WINDOW_US: u64 = 1000;

impl PolarityFrames {
    fn open(
        path: &Path,
        gt: Option<&Path>,
        max_frames: usize,
        shape: Shape,
        consecutive: bool,
        (source, pool): (InputSource, usize),
    ) -> anyhow::Result<PolarityFrames> {
        anyhow::ensure!(
            shape.c == 1 || shape.c == 2,
            "the model's input {shape} has {} channels; a recording gives 1 (polarities merged) or 2 (OFF, ON)",
            shape.c
        );
        anyhow::ensure!(
            [1, 2, 4].contains(&pool),
            "DVS pooling {pool} is not one of 1, 2, 4"
        );
        let reader = Reader::open(path, &OpenOptions::default())
            .with_context(|| format!("cannot read {}", path.display()))?;
        let g = geometry(&reader, path)?;
        let dvs = source == InputSource::Dvs;
        let (k, pool) = if dvs {
            (super::dvs_binning(g.width, g.height), pool)
        } else {
            (1, 1)
        };
        let scale = k * pool;
        let (iw, ih) = (
            (g.width as usize).div_ceil(k) / pool,
            (g.height as usize).div_ceil(k) / pool,
        );
        anyhow::ensure!(
            shape.w <= iw && shape.h <= ih,
            "the model's input {shape} is larger than the {iw}x{ih} image {} gives (camera {}x{}{})",
            if dvs { "the DVS" } else { "the camera" },
            g.width,
            g.height,
            if dvs {
                format!(", binned by {k}, DVS pooling {pool}")
            } else {
                String::new()
            }
        );
        let truth = gt.map(load_truth).transpose()?;
        Ok(PolarityFrames {
            reader,
            truth,
            shape,
            max_frames,
            consecutive,
            dvs,
            scale,
            image: (iw, ih),
            data: vec![0; shape.len()],
            events_in: 0,
            window: None,
            windows: 0,
            taken: 0,
            ready: VecDeque::new(),
            batch: Vec::with_capacity(1 << 16),
            pos: 0,
            stopped: false,
        })
    }

    /// The crop of the window centred at `t`: on the ground truth, else the image's
    /// centre, clamped to the image.
    fn crop_at(&self, t: u64) -> (usize, usize) {
        let (iw, ih) = self.image;
        let scale = self.scale as f64;
        let (cx, cy) = self
            .truth
            .as_ref()
            .and_then(|tr| tr.at(t))
            .map(|(x, y)| (x / scale, y / scale))
            .unwrap_or((iw as f64 / 2.0, ih as f64 / 2.0));
        let place = |c: f64, n: usize, img: usize| -> usize {
            ((c - n as f64 / 2.0).round().max(0.0) as usize).min(img - n)
        };
        (place(cx, self.shape.w, iw), place(cy, self.shape.h, ih))
    }

    /// Ends the window that started at `t0`: a frame if it had events (and the ball in
    /// view, with ground truth) and frames are still wanted.
    fn close(&mut self, t0: u64, crop: (usize, usize)) {
        let wanted = (self.consecutive && self.taken > 0)
            || self.events_in > 0
                && self
                    .truth
                    .as_ref()
                    .is_none_or(|tr| tr.at(t0 + WINDOW_US / 2).is_some());
        if wanted && self.taken < self.max_frames {
            let data = std::mem::replace(&mut self.data, vec![0; self.shape.len()]);
            if let Ok(frame) = Frame::new(self.shape, data) {
                self.ready.push_back(Input {
                    frame,
                    origin: Some(((crop.0 * self.scale) as u16, (crop.1 * self.scale) as u16)),
                    t_start_us: Some(t0),
                    scale: self.scale as u32,
                });
                self.taken += 1;
            }
        }
        self.data.fill(0);
        self.events_in = 0;
    }

    fn next_batch(&mut self, want: usize, out: &mut Vec<Input>) -> anyhow::Result<()> {
        let (fw, fh) = (self.shape.w, self.shape.h);
        while self.ready.len() < want && !self.stopped {
            if self.pos == self.batch.len() {
                self.batch.clear();
                self.pos = 0;
                if self.reader.read_batch(&mut self.batch)? == 0 {
                    self.stop();
                    break;
                }
            }
            let e = self.batch[self.pos];
            self.pos += 1;
            let crop = match self.window {
                Some(w) if e.t_us < w.0 + WINDOW_US => w.1,
                _ => {
                    if let Some((t0, crop)) = self.window {
                        self.close(t0, crop);
                        self.windows += 1;
                        if self.taken >= self.max_frames
                            || self.windows > self.max_frames.saturating_mul(1000)
                        {
                            self.stop();
                            break;
                        }
                    }
                    // Windows on a 1 ms grid from the first event (as the ROI framer).
                    let t0 = match self.window {
                        Some((t, _)) => t + (e.t_us - t) / WINDOW_US * WINDOW_US,
                        None => e.t_us,
                    };
                    if let (true, Some((t, _))) = (self.consecutive && self.taken > 0, self.window)
                    {
                        // Time goes on between events: the windows no event fell into are
                        // empty steps.
                        let mut te = t + WINDOW_US;
                        while te < t0 && self.taken < self.max_frames {
                            let crop = self.crop_at(te + WINDOW_US / 2);
                            self.close(te, crop);
                            te += WINDOW_US;
                        }
                        if self.taken >= self.max_frames {
                            self.stop();
                            break;
                        }
                    }
                    let w = (t0, self.crop_at(t0 + WINDOW_US / 2));
                    self.window = Some(w);
                    w.1
                }
            };
            let (x, y) = (e.x as usize / self.scale, e.y as usize / self.scale);
            if x < crop.0 || y < crop.1 || x >= crop.0 + fw || y >= crop.1 + fh {
                continue;
            }
            let c = if self.shape.c == 2 {
                (e.p & 1) as usize
            } else {
                0
            };
            let i = (c * fh + (y - crop.1)) * fw + (x - crop.0);
            self.data[i] = if self.dvs { self.data[i] + 1 } else { 1 };
            self.events_in += 1;
        }
        out.extend(self.ready.drain(..));
        Ok(())
    }

    /// No more events: the open window ends.
    fn stop(&mut self) {
        if let Some((t0, crop)) = self.window {
            self.close(t0, crop);
        }
        self.stopped = true;
    }
}
