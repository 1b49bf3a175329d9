//! Framing as in the seed paper: fixed windows (1 ms) of events become binary frames
//! (64x64, 1 where at least one event fell, polarity ignored), cropped by a region of
//! interest centred on the last estimated ball position and clamped at the sensor edges.
//!
//! [`Framer`] is push-based: feed it time-ordered events with [`Framer::push_events`]; it
//! calls back with every completed frame (empty windows included, so frame `k` covers
//! `[t0 + k w, t0 + (k+1) w)`; only across a gap of more than [`MAX_EMPTY_RUN`] windows are
//! the empty frames skipped), and the callback may return a new ball position,
//! which centres the ROI of the next window. [`Framer::set_center`] does the same from
//! outside. [`Tracker`] offers simple position estimators; [`NpyWriter`] stores frames.

use std::fs::File;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::Path;

use super::truth::GroundTruth;
use super::{Event, Geometry};

/// Longest run of empty frames emitted across a gap in the events (100 s of 1 ms frames).
pub const MAX_EMPTY_RUN: u64 = 100_000;

/// What the framer needs to know.
#[derive(Debug, Clone)]
pub struct FramerConfig {
    /// Window length in microseconds (the paper: 1000).
    pub window_us: u64,
    /// Frame side in pixels (the paper: 64).
    pub size: u16,
    /// Sensor size, for clamping the ROI.
    pub geometry: Geometry,
    /// Centre of the start region, in sensor pixels.
    pub start_center: (f32, f32),
    /// Start of the first window; default: the first event's time.
    pub t_start_us: Option<u64>,
}

impl Default for FramerConfig {
    fn default() -> Self {
        FramerConfig {
            window_us: 1000,
            size: 64,
            geometry: Geometry::EVK4,
            start_center: (640.0, 360.0),
            t_start_us: None,
        }
    }
}

/// A square crop of the sensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Roi {
    /// Left column.
    pub x0: u16,
    /// Top row.
    pub y0: u16,
    /// Side in pixels.
    pub size: u16,
}

impl Roi {
    /// The ROI of side `size` centred on `(cx, cy)` and clamped inside `g` (at the left
    /// or top edge when the sensor is smaller than the ROI).
    pub fn centered(cx: f32, cy: f32, size: u16, g: Geometry) -> Roi {
        let clamp = |c: f32, side: u16| -> u16 {
            let max = side.saturating_sub(size) as f32;
            let v = (c - size as f32 / 2.0).round();
            // NaN goes to the edge rather than anywhere undefined.
            if v.is_nan() {
                0
            } else {
                v.clamp(0.0, max) as u16
            }
        };
        Roi {
            x0: clamp(cx, g.width),
            y0: clamp(cy, g.height),
            size,
        }
    }

    /// Whether the sensor pixel lies inside, and its index in the frame if so.
    #[inline]
    pub fn index(&self, x: u16, y: u16) -> Option<usize> {
        let dx = x.wrapping_sub(self.x0);
        let dy = y.wrapping_sub(self.y0);
        (dx < self.size && dy < self.size).then(|| dy as usize * self.size as usize + dx as usize)
    }
}

/// One binary frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Window number, from 0.
    pub index: u64,
    /// Window start in microseconds.
    pub t_start_us: u64,
    /// Window length in microseconds.
    pub window_us: u64,
    /// The crop used.
    pub roi: Roi,
    /// Events that fell inside the ROI (several may hit one pixel).
    pub events: u32,
    /// `size * size` bytes, row-major, 0 or 1.
    pub pixels: Vec<u8>,
}

impl Frame {
    /// Number of pixels set.
    pub fn set_pixels(&self) -> usize {
        // Summed in bytes, 255 at a time, then widened: the compiler vectorises this in
        // whole registers (a `filter().count()` widened every byte to 64 bits).
        self.pixels
            .chunks(255)
            .map(|c| c.iter().map(|&p| u8::from(p != 0)).sum::<u8>() as usize)
            .sum()
    }

    /// Centroid of the set pixels in sensor coordinates, if any is set.
    pub fn centroid(&self) -> Option<(f32, f32)> {
        let s = self.roi.size as usize;
        let (mut n, mut sx, mut sy) = (0usize, 0usize, 0usize);
        for (i, &p) in self.pixels.iter().enumerate() {
            if p != 0 {
                n += 1;
                sx += i % s;
                sy += i / s;
            }
        }
        (n > 0).then(|| {
            (
                self.roi.x0 as f32 + sx as f32 / n as f32 + 0.5,
                self.roi.y0 as f32 + sy as f32 / n as f32 + 0.5,
            )
        })
    }
}

/// Turns a time-ordered event stream into frames.
pub struct Framer {
    cfg: FramerConfig,
    center: (f32, f32),
    frame: Frame,
    started: bool,
}

impl Framer {
    /// A framer whose first ROI is centred on `cfg.start_center`.
    pub fn new(cfg: FramerConfig) -> Framer {
        let size = cfg.size.max(1);
        let cfg = FramerConfig {
            size,
            window_us: cfg.window_us.max(1),
            ..cfg
        };
        let roi = Roi::centered(cfg.start_center.0, cfg.start_center.1, size, cfg.geometry);
        Framer {
            center: cfg.start_center,
            frame: Frame {
                index: 0,
                t_start_us: cfg.t_start_us.unwrap_or(0),
                window_us: cfg.window_us,
                roi,
                events: 0,
                pixels: vec![0; size as usize * size as usize],
            },
            started: cfg.t_start_us.is_some(),
            cfg,
        }
    }

    /// The ROI of the window being filled.
    pub fn roi(&self) -> Roi {
        self.frame.roi
    }

    /// Frames completed so far.
    pub fn frames_done(&self) -> u64 {
        self.frame.index
    }

    /// The current ball position estimate.
    pub fn center(&self) -> (f32, f32) {
        self.center
    }

    /// Moves the ROI centre; the window being filled keeps its crop, the next one uses it.
    pub fn set_center(&mut self, x: f32, y: f32) {
        self.center = (x, y);
    }

    fn emit<F: FnMut(&Frame) -> Option<(f32, f32)>>(&mut self, on_frame: &mut F) {
        if let Some((x, y)) = on_frame(&self.frame) {
            self.center = (x, y);
        }
        let f = &mut self.frame;
        f.index += 1;
        f.t_start_us += self.cfg.window_us;
        f.events = 0;
        f.pixels.fill(0);
        f.roi = Roi::centered(
            self.center.0,
            self.center.1,
            self.cfg.size,
            self.cfg.geometry,
        );
    }

    /// Feeds events (non-decreasing in time); `on_frame` gets each completed frame and
    /// may return a new ball position for the next window's ROI.
    pub fn push_events<F: FnMut(&Frame) -> Option<(f32, f32)>>(
        &mut self,
        events: &[Event],
        mut on_frame: F,
    ) {
        for e in events {
            if !self.started {
                self.started = true;
                self.frame.t_start_us = e.t_us;
            }
            if e.t_us < self.frame.t_start_us {
                continue;
            }
            let w = self.cfg.window_us;
            if e.t_us >= self.frame.t_start_us + w {
                self.emit(&mut on_frame);
                let gap = (e.t_us - self.frame.t_start_us) / w;
                if gap > MAX_EMPTY_RUN {
                    // A corrupt timestamp must not make us emit billions of empty frames:
                    // past this many, jump (indices stay those of the time grid).
                    self.frame.index += gap;
                    self.frame.t_start_us += gap * w;
                }
                while e.t_us >= self.frame.t_start_us + w {
                    self.emit(&mut on_frame);
                }
            }
            if let Some(i) = self.frame.roi.index(e.x, e.y) {
                self.frame.pixels[i] = 1;
                self.frame.events += 1;
            }
        }
    }

    /// Emits the last, partly filled window (if any event started the stream).
    pub fn finish<F: FnMut(&Frame) -> Option<(f32, f32)>>(&mut self, mut on_frame: F) {
        if self.started {
            self.emit(&mut on_frame);
        }
    }
}

/// Simple ball-position estimators for the frames command.
#[derive(Debug, Clone)]
pub enum Tracker {
    /// Keep the start region.
    Fixed,
    /// Centroid of the last frame's set pixels (when at least 4 are set).
    Centroid,
    /// Ground truth: `(t_us, x, y)` rows from a synth ground-truth CSV.
    GroundTruth(Vec<(u64, f32, f32)>),
}

impl Tracker {
    /// Reads a ground-truth CSV (see [`GroundTruth::load`]); its visible rows are the track.
    pub fn from_gt_csv(path: &Path) -> io::Result<Tracker> {
        let g = GroundTruth::load(path)
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, e.to_string()))?;
        Ok(Tracker::from_truth(&g))
    }

    /// [`Tracker::GroundTruth`] from ground truth already read (what [`Self::from_gt_csv`]
    /// gives for its file), for callers that score against the same file.
    pub fn from_truth(g: &GroundTruth) -> Tracker {
        Tracker::GroundTruth(
            g.rows
                .iter()
                .filter(|r| r.visible)
                .map(|r| (r.t_us, r.x as f32, r.y as f32))
                .collect(),
        )
    }

    /// The position to centre the next window on, given the frame just completed.
    pub fn estimate(&self, f: &Frame) -> Option<(f32, f32)> {
        match self {
            Tracker::Fixed => None,
            Tracker::Centroid => {
                if f.set_pixels() >= 4 {
                    f.centroid()
                } else {
                    None
                }
            }
            Tracker::GroundTruth(rows) => {
                let t = f.t_start_us + f.window_us;
                let i = rows.partition_point(|r| r.0 <= t);
                // Only a recent ground-truth sample counts: between flights, keep still.
                let r = rows.get(i.checked_sub(1)?)?;
                (t - r.0 <= 2 * f.window_us).then_some((r.1, r.2))
            }
        }
    }
}

/// Writes frames to one `.npy` file of dtype uint8 and shape `(N, size, size)`, patching
/// N into the header at the end.
pub struct NpyWriter {
    out: BufWriter<File>,
    size: u16,
    frames: u64,
}

fn npy_header(n: u64, size: u16) -> Vec<u8> {
    // N is padded to a fixed width so the header can be rewritten in place.
    let dict =
        format!("{{'descr': '|u1', 'fortran_order': False, 'shape': ({n:>20}, {size}, {size}), }}");
    let mut h = b"\x93NUMPY\x01\x00".to_vec();
    let unpadded = 10 + dict.len() + 1;
    let total = unpadded.div_ceil(64) * 64;
    let hlen = (total - 10) as u16;
    h.extend_from_slice(&hlen.to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h.resize(total - 1, b' ');
    h.push(b'\n');
    h
}

impl NpyWriter {
    /// Creates the file with a placeholder header.
    pub fn create(path: &Path, size: u16) -> io::Result<NpyWriter> {
        let mut out = BufWriter::with_capacity(1 << 20, File::create(path)?);
        out.write_all(&npy_header(0, size))?;
        Ok(NpyWriter {
            out,
            size,
            frames: 0,
        })
    }

    /// Appends one frame of `size * size` bytes.
    pub fn push(&mut self, pixels: &[u8]) -> io::Result<()> {
        if pixels.len() != self.size as usize * self.size as usize {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "frame size does not match the .npy shape",
            ));
        }
        self.frames += 1;
        self.out.write_all(pixels)
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Writes the final header.
    pub fn finish(&mut self) -> io::Result<()> {
        self.out.flush()?;
        let f = self.out.get_mut();
        f.seek(SeekFrom::Start(0))?;
        f.write_all(&npy_header(self.frames, self.size))?;
        f.seek(SeekFrom::End(0))?;
        f.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_pixels_counts_past_a_byte() {
        // Counts summed in bytes must carry: 4,096 set, then every third pixel but the last
        // (1,365), then none; a pixel other than 0 or 1 counts once.
        let mut f = Frame {
            index: 0,
            t_start_us: 0,
            window_us: 1000,
            roi: Roi {
                x0: 0,
                y0: 0,
                size: 64,
            },
            events: 0,
            pixels: vec![1; 4096],
        };
        assert_eq!(f.set_pixels(), 4096);
        for (i, p) in f.pixels.iter_mut().enumerate() {
            *p = if i % 3 == 0 && i < 4095 {
                2 + (i % 200) as u8
            } else {
                0
            };
        }
        assert_eq!(f.set_pixels(), (0..4095).filter(|i| i % 3 == 0).count());
        f.pixels.fill(0);
        assert_eq!(f.set_pixels(), 0);
    }
}
