//! Event-camera recordings: readers, writers, framing, synthetic flights.
//!
//! # Reading events
//!
//! [`Reader::open`] detects the format from the file's first bytes (or takes the one forced in
//! [`OpenOptions::format`]) and decodes it in fixed-size chunks, so memory stays bounded
//! whatever the file's size. [`Reader::read_batch`] appends the next batch of [`Event`]s to a
//! caller-owned vector; [`Reader::events`] wraps that in an iterator for convenience.
//!
//! ```no_run
//! use neurochip::trace::{OpenOptions, Reader};
//! let mut r = Reader::open("rally.raw".as_ref(), &OpenOptions::default()).unwrap();
//! let mut batch = Vec::new();
//! while r.read_batch(&mut batch).unwrap() > 0 {
//!     for ev in &batch { let _ = (ev.t_us, ev.x, ev.y, ev.p); }
//!     batch.clear();
//! }
//! ```
//!
//! Bad data is an error by default ([`TraceError::Data`], naming the file, the byte offset
//! and a [`Problem`]); with [`OpenOptions::lenient`] the reader skips it and counts it in
//! [`Stats`]. No size read from a file is ever used to allocate before the bytes it
//! announces have actually been read.
//!
//! # Speed
//!
//! `cargo bench --bench trace` on the 2-core development VM (shared and noisy; one sitting):
//! EVT 3.0 of the real EVK4 file 120 M events/s (it is sparse: 3.84 words per event, so
//! 460 M words/s; the fast loop skips repeated TIME_HIGH and OTHERS words found by a
//! vectorised pre-pass); a dense synthetic EVT 3.0 stream 197 M events/s; `.dat` 222,
//! EVT 2.0 306, AEDAT 4.0 14 (its file is mostly frame packets); framing 318 M events/s. A
//! memcpy moves 18.2 GiB/s (read plus write) on the same machine.
//!
//! EVT 2.0 and `.dat` mirror EVT 3.0's scheme: a fast loop without data-dependent branches
//! per block of 1024 words or records, and any block with a problem (or a time wrap) decoded
//! again by the exact loop, which alone reports, so error offsets and lenient counts are the
//! exact loop's. `cargo bench --bench trace -- minimal` holds both against a minimal decoding
//! loop over the same bytes in one sitting (issue 15; figures in the README).
//!
//! # Frames
//!
//! [`framing::Framer`] turns events into the paper's 1 ms, 64x64 binary frames cropped by a
//! region of interest that follows the ball. [`synth`] makes ball flights with ground truth;
//! [`writer`] writes EVT 3.0 and CSV.

use std::fmt;
use std::fs::File;
use std::io::{self, Read};
use std::path::{Path, PathBuf};

pub mod aedat4;
pub mod cache;
pub mod csv;
pub mod dat;
pub mod detect;
pub mod evt2;
pub mod evt21;
pub mod evt3;
pub mod framing;
pub mod synth;
pub mod truth;
pub mod writer;

/// Test data shared by the decoders' fast-vs-exact tests.
#[cfg(test)]
pub(crate) mod testdata {
    /// Marsaglia's xorshift64 from `s`: cheap, seeded noise for the decoders' tests.
    pub fn xorshift(mut s: u64) -> impl FnMut() -> u64 {
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        }
    }

    /// The body (after the `%` header lines) of a real recording in
    /// `../shared/data/events/`; `None`, with a line saying so, where the file is absent.
    pub fn shared_recording_body(name: &str) -> Option<Vec<u8>> {
        let p = format!(
            "{}/../shared/data/events/{name}",
            env!("CARGO_MANIFEST_DIR")
        );
        let Ok(file) = std::fs::read(&p) else {
            println!("skipping: {p} is absent");
            return None;
        };
        let mut at = 0;
        while file.get(at) == Some(&b'%') {
            at += file[at..]
                .iter()
                .position(|&b| b == b'\n')
                .expect("header line")
                + 1;
        }
        Some(file[at..].to_vec())
    }
}

/// One change-detection event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Event {
    /// Timestamp in microseconds, in the recording's own time base (never shifted).
    pub t_us: u64,
    /// Column, 0 at the left.
    pub x: u16,
    /// Row, 0 at the top.
    pub y: u16,
    /// Polarity: 1 ON (brighter), 0 OFF.
    pub p: u8,
}

/// Sensor size in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    /// Columns.
    pub width: u16,
    /// Rows.
    pub height: u16,
}

impl Geometry {
    /// The Prophesee EVK4 (Sony IMX636).
    pub const EVK4: Geometry = Geometry {
        width: 1280,
        height: 720,
    };
}

impl fmt::Display for Geometry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}", self.width, self.height)
    }
}

impl std::str::FromStr for Geometry {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (w, h) = s
            .split_once(['x', 'X'])
            .ok_or_else(|| format!("geometry `{s}` is not WIDTHxHEIGHT"))?;
        let width: u16 = w
            .trim()
            .parse()
            .map_err(|_| format!("bad width in `{s}`"))?;
        let height: u16 = h
            .trim()
            .parse()
            .map_err(|_| format!("bad height in `{s}`"))?;
        if width == 0 || height == 0 {
            return Err(format!("geometry `{s}` has a zero side"));
        }
        Ok(Geometry { width, height })
    }
}

/// A recording format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Format {
    /// Prophesee EVT 3.0 `.raw` (16-bit stateful words).
    Evt3,
    /// Prophesee EVT 2.0 `.raw` (32-bit words).
    Evt2,
    /// Prophesee EVT 2.1 `.raw` (64-bit vectorised words).
    Evt21,
    /// Prophesee legacy `.dat` (8-byte records).
    Dat,
    /// Text, one `t_us,x,y,p` event a line.
    Csv,
    /// iniVation AEDAT 4.0 (flatbuffers packets, optionally LZ4-compressed).
    Aedat4,
}

impl Format {
    /// Every format, in a fixed order.
    pub const ALL: [Format; 6] = [
        Format::Evt3,
        Format::Evt2,
        Format::Evt21,
        Format::Dat,
        Format::Csv,
        Format::Aedat4,
    ];

    /// The stable lower-case name used on the command line and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Format::Evt3 => "evt3",
            Format::Evt2 => "evt2",
            Format::Evt21 => "evt21",
            Format::Dat => "dat",
            Format::Csv => "csv",
            Format::Aedat4 => "aedat4",
        }
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let l = s.to_ascii_lowercase().replace(['.', '_', '-', ' '], "");
        Ok(match l.as_str() {
            "evt3" | "evt30" => Format::Evt3,
            "evt2" | "evt20" => Format::Evt2,
            "evt21" => Format::Evt21,
            "dat" => Format::Dat,
            "csv" => Format::Csv,
            "aedat4" | "aedat" | "aedat40" => Format::Aedat4,
            _ => {
                return Err(format!(
                    "unknown format `{s}` (evt3, evt2, evt21, dat, csv, aedat4)"
                ))
            }
        })
    }
}

/// What was wrong with a piece of data. The stable names are used in messages and JSON.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Problem {
    /// The file ends inside a word, record, line or packet.
    Truncated,
    /// A word or record that the format does not define, or that cannot be parsed.
    CorruptWord,
    /// An event whose column or row lies outside the sensor geometry.
    OutOfRange,
    /// A timestamp earlier than the one before it (wraps of the time counter excepted).
    TimeBackwards,
    /// Bytes after the header that do not start a valid event stream.
    GarbageAfterHeader,
}

impl Problem {
    /// Every problem, in a fixed order.
    pub const ALL: [Problem; 5] = [
        Problem::Truncated,
        Problem::CorruptWord,
        Problem::OutOfRange,
        Problem::TimeBackwards,
        Problem::GarbageAfterHeader,
    ];

    /// Stable snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            Problem::Truncated => "truncated",
            Problem::CorruptWord => "corrupt_word",
            Problem::OutOfRange => "out_of_range",
            Problem::TimeBackwards => "time_backwards",
            Problem::GarbageAfterHeader => "garbage_after_header",
        }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Errors of the trace module. Every variant is fatal for the reader that returned it.
#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    /// Reading or writing failed at the operating-system level.
    #[error("{}: at byte {offset}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Byte offset reached when it failed.
        offset: u64,
        /// The underlying error.
        #[source]
        source: io::Error,
    },
    /// The header is unusable: unknown format, missing geometry, a header too long.
    #[error("{}: at byte {offset}: bad header: {reason}", path.display())]
    Header {
        /// The file.
        path: PathBuf,
        /// Byte offset of the offending header line.
        offset: u64,
        /// What is wrong.
        reason: String,
    },
    /// Bad event data (not raised in lenient mode, where it is counted instead).
    #[error("{}: at byte {offset}: {problem}: {reason}", path.display())]
    Data {
        /// The file.
        path: PathBuf,
        /// Byte offset of the first byte of the offending word, record, line or packet.
        offset: u64,
        /// Which kind of problem.
        problem: Problem,
        /// Details.
        reason: String,
    },
}

impl TraceError {
    /// The byte offset the error refers to.
    pub fn offset(&self) -> u64 {
        match self {
            TraceError::Io { offset, .. }
            | TraceError::Header { offset, .. }
            | TraceError::Data { offset, .. } => *offset,
        }
    }

    /// The problem kind, for data errors.
    pub fn problem(&self) -> Option<Problem> {
        match self {
            TraceError::Data { problem, .. } => Some(*problem),
            _ => None,
        }
    }
}

/// How to open a recording.
#[derive(Debug, Clone, Default)]
pub struct OpenOptions {
    /// Force a format instead of detecting it.
    pub format: Option<Format>,
    /// Force a geometry instead of reading it from the header.
    pub geometry: Option<Geometry>,
    /// Skip and count bad data instead of failing on the first problem.
    pub lenient: bool,
}

/// Counters of what a reader decoded and skipped.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Stats {
    /// Events delivered.
    pub events: u64,
    /// Problems skipped in lenient mode, indexed like [`Problem::ALL`].
    pub problems: [u64; 5],
    /// Well-formed words or packets that carry no change-detection event (triggers, rate
    /// counters, AEDAT frames and IMU packets, ...).
    pub other: u64,
    /// Events decoded before the first time base of the stream, dropped like openeb does.
    pub before_time_base: u64,
}

impl Stats {
    /// Count of one problem kind.
    pub fn problem(&self, p: Problem) -> u64 {
        self.problems[p as usize]
    }

    /// Total problems skipped.
    pub fn skipped(&self) -> u64 {
        self.problems.iter().sum()
    }
}

/// Geometry used when a format carries none and none was given: nothing is out of range.
pub(crate) const UNBOUNDED: Geometry = Geometry {
    width: u16::MAX,
    height: u16::MAX,
};

/// State shared by every decoder: where errors go, and the counters.
pub(crate) struct Ctx {
    pub path: PathBuf,
    pub lenient: bool,
    pub stats: Stats,
}

impl Ctx {
    /// Reports a problem: an error in strict mode, a count in lenient mode.
    #[cold]
    pub fn problem(
        &mut self,
        problem: Problem,
        offset: u64,
        reason: impl FnOnce() -> String,
    ) -> Result<(), TraceError> {
        if self.lenient {
            self.stats.problems[problem as usize] += 1;
            Ok(())
        } else {
            Err(TraceError::Data {
                path: self.path.clone(),
                offset,
                problem,
                reason: reason(),
            })
        }
    }

    pub fn io(&self, offset: u64, source: io::Error) -> TraceError {
        TraceError::Io {
            path: self.path.clone(),
            offset,
            source,
        }
    }

    pub fn header(&self, offset: u64, reason: impl Into<String>) -> TraceError {
        TraceError::Header {
            path: self.path.clone(),
            offset,
            reason: reason.into(),
        }
    }
}

/// Size of the read buffer: big enough to amortise system calls, small enough for L2.
pub(crate) const CHUNK: usize = 256 * 1024;

/// A byte source read in fixed-size chunks, tracking the file offset of what it holds.
pub(crate) struct Input {
    src: Box<dyn Read + Send>,
    buf: Vec<u8>,
    start: usize,
    end: usize,
    /// File offset of `buf[start]`.
    pub offset: u64,
    pub eof: bool,
}

impl Input {
    pub fn new(src: Box<dyn Read + Send>) -> Input {
        Input {
            src,
            buf: vec![0; CHUNK],
            start: 0,
            end: 0,
            offset: 0,
            eof: false,
        }
    }

    /// The bytes held and not yet consumed.
    pub fn data(&self) -> &[u8] {
        &self.buf[self.start..self.end]
    }

    pub fn consume(&mut self, n: usize) {
        debug_assert!(n <= self.end - self.start);
        self.start += n;
        self.offset += n as u64;
    }

    /// Moves the unconsumed tail to the front and reads until the buffer is full or the
    /// source ends. Returns the number of bytes now held.
    pub fn fill(&mut self) -> io::Result<usize> {
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        while !self.eof && self.end < self.buf.len() {
            match self.src.read(&mut self.buf[self.end..]) {
                Ok(0) => self.eof = true,
                Ok(n) => self.end += n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        Ok(self.end - self.start)
    }

    /// Makes at least `n` bytes available if the source has them (`n` <= CHUNK).
    pub fn want(&mut self, n: usize) -> io::Result<bool> {
        if self.end - self.start >= n {
            return Ok(true);
        }
        self.fill()?;
        Ok(self.end - self.start >= n)
    }

    /// Reads exactly `n` bytes into `dst` (appended), for payloads that can exceed a chunk.
    /// `dst` grows only as bytes actually arrive, so a lying length costs nothing.
    /// Returns false when the source ended first.
    pub fn read_into(&mut self, n: u64, dst: &mut Vec<u8>) -> io::Result<bool> {
        let mut left = n;
        while left > 0 {
            if self.end == self.start {
                self.fill()?;
                if self.end == self.start {
                    return Ok(false);
                }
            }
            let take = (left as usize).min(self.end - self.start);
            dst.extend_from_slice(&self.buf[self.start..self.start + take]);
            self.consume(take);
            left -= take as u64;
        }
        Ok(true)
    }
}

/// The decoders behind a [`Reader`].
pub(crate) enum Decoder {
    Evt3(evt3::Evt3Decoder),
    Evt2(evt2::Evt2Decoder),
    Evt21(evt21::Evt21Decoder),
    Dat(dat::DatDecoder),
    Csv(csv::CsvDecoder),
    Aedat4(Box<aedat4::Aedat4Decoder>),
}

/// A streaming reader of one recording.
pub struct Reader {
    input: Input,
    ctx: Ctx,
    format: Format,
    geometry: Option<Geometry>,
    header: detect::Header,
    decoder: Decoder,
    done: bool,
}

impl Reader {
    /// Opens a file, detecting its format unless one is forced.
    pub fn open(path: &Path, opts: &OpenOptions) -> Result<Reader, TraceError> {
        let f = File::open(path).map_err(|source| TraceError::Io {
            path: path.to_path_buf(),
            offset: 0,
            source,
        })?;
        Reader::from_read(path, Box::new(f), opts)
    }

    /// Reads from any byte source; `name` is used in error messages and for the file
    /// extension hint in format detection.
    pub fn from_read(
        name: &Path,
        src: Box<dyn Read + Send>,
        opts: &OpenOptions,
    ) -> Result<Reader, TraceError> {
        let mut input = Input::new(src);
        let mut ctx = Ctx {
            path: name.to_path_buf(),
            lenient: opts.lenient,
            stats: Stats::default(),
        };
        let header = detect::read_header(&mut input, &mut ctx, opts.format)?;
        let format = header.format;
        if let (None, Some((offset, why))) = (opts.geometry, &header.bad_geometry) {
            return Err(ctx.header(
                *offset,
                format!("{why} (give the sensor size with --geometry WIDTHxHEIGHT to override)"),
            ));
        }
        let geometry = opts.geometry.or(header.geometry);
        let need_geometry = matches!(
            format,
            Format::Evt3 | Format::Evt2 | Format::Evt21 | Format::Dat
        );
        if need_geometry && geometry.is_none() {
            return Err(ctx.header(
                input.offset,
                format!(
                    "no geometry in the {format} header and none recognised from the sensor \
                     name: give it (e.g. --geometry 1280x720)"
                ),
            ));
        }
        let g = geometry.unwrap_or(UNBOUNDED);
        let decoder = match format {
            Format::Evt3 => Decoder::Evt3(evt3::Evt3Decoder::new(g, header.time_base_us)),
            Format::Evt2 => Decoder::Evt2(evt2::Evt2Decoder::new(g)),
            Format::Evt21 => Decoder::Evt21(evt21::Evt21Decoder::new(g, header.evt21_legacy)),
            Format::Dat => Decoder::Dat(dat::DatDecoder::new(g)),
            Format::Csv => Decoder::Csv(csv::CsvDecoder::new(g)),
            Format::Aedat4 => {
                let (d, geo) = aedat4::Aedat4Decoder::new(&mut input, &mut ctx, opts.geometry)?;
                return Ok(Reader {
                    input,
                    ctx,
                    format,
                    geometry: Some(geo),
                    header,
                    decoder: Decoder::Aedat4(Box::new(d)),
                    done: false,
                });
            }
        };
        Ok(Reader {
            input,
            ctx,
            format,
            geometry,
            header,
            decoder,
            done: false,
        })
    }

    /// Decodes from an in-memory buffer (benches, fuzzing, tests).
    pub fn from_bytes(
        name: &Path,
        bytes: Vec<u8>,
        opts: &OpenOptions,
    ) -> Result<Reader, TraceError> {
        Reader::from_read(name, Box::new(io::Cursor::new(bytes)), opts)
    }

    /// The format being decoded.
    pub fn format(&self) -> Format {
        self.format
    }

    /// The sensor geometry, when the file or the options give one (CSV may have none).
    pub fn geometry(&self) -> Option<Geometry> {
        self.geometry
    }

    /// The header's `key value` lines, in file order.
    pub fn header_fields(&self) -> &[(String, String)] {
        &self.header.fields
    }

    /// Counters so far.
    pub fn stats(&self) -> &Stats {
        &self.ctx.stats
    }

    /// Appends the next batch of events to `out` and returns how many were appended;
    /// 0 means the end of the recording. A batch holds at most a few hundred thousand
    /// events (one input chunk's worth).
    pub fn read_batch(&mut self, out: &mut Vec<Event>) -> Result<usize, TraceError> {
        let before = out.len();
        while !self.done && out.len() == before {
            let held = self
                .input
                .fill()
                .map_err(|e| self.ctx.io(self.input.offset, e))?;
            let eof = self.input.eof;
            if held == 0 && eof {
                self.done = true;
                break;
            }
            let offset = self.input.offset;
            let used = {
                let data = &self.input.buf[self.input.start..self.input.end];
                match &mut self.decoder {
                    Decoder::Evt3(d) => d.decode(data, offset, eof, &mut self.ctx, out)?,
                    Decoder::Evt2(d) => d.decode(data, offset, eof, &mut self.ctx, out)?,
                    Decoder::Evt21(d) => d.decode(data, offset, eof, &mut self.ctx, out)?,
                    Decoder::Dat(d) => d.decode(data, offset, eof, &mut self.ctx, out)?,
                    Decoder::Csv(d) => d.decode(data, offset, eof, &mut self.ctx, out)?,
                    Decoder::Aedat4(_) => 0,
                }
            };
            if let Decoder::Aedat4(d) = &mut self.decoder {
                if !d.next_packet(&mut self.input, &mut self.ctx, out)? {
                    self.done = true;
                }
                continue;
            }
            self.input.consume(used);
            if eof && used == 0 {
                // Whatever is left cannot form a unit; the decoder has already reported it.
                self.done = true;
            }
        }
        let n = out.len() - before;
        self.ctx.stats.events += n as u64;
        Ok(n)
    }

    /// An iterator over all remaining events, batch by batch under the hood.
    pub fn events(self) -> Events {
        Events {
            reader: self,
            batch: Vec::new(),
            pos: 0,
        }
    }
}

/// Iterator returned by [`Reader::events`].
pub struct Events {
    reader: Reader,
    batch: Vec<Event>,
    pos: usize,
}

impl Events {
    /// The underlying reader (for its stats after iteration).
    pub fn reader(&self) -> &Reader {
        &self.reader
    }
}

impl Iterator for Events {
    type Item = Result<Event, TraceError>;
    fn next(&mut self) -> Option<Self::Item> {
        if self.pos == self.batch.len() {
            self.batch.clear();
            self.pos = 0;
            match self.reader.read_batch(&mut self.batch) {
                Ok(0) => return None,
                Ok(_) => {}
                Err(e) => return Some(Err(e)),
            }
        }
        let ev = self.batch[self.pos];
        self.pos += 1;
        Some(Ok(ev))
    }
}

/// Summary of a whole recording, as `neurochip trace info` prints it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Format name.
    pub format: String,
    /// Sensor columns (for CSV without geometry: largest x seen + 1).
    pub width: u32,
    /// Sensor rows (for CSV without geometry: largest y seen + 1).
    pub height: u32,
    /// Events decoded.
    pub events: u64,
    /// First timestamp (0 when there are no events).
    pub t_first_us: u64,
    /// Last timestamp (0 when there are no events).
    pub t_last_us: u64,
    /// `t_last_us - t_first_us`.
    pub duration_us: u64,
    /// Fraction of ON events.
    pub on_fraction: f64,
    /// Events per second over the duration (0 for a zero duration).
    pub rate_ev_per_s: f64,
    /// Problems skipped in lenient mode, by stable name.
    pub skipped: std::collections::BTreeMap<String, u64>,
    /// Words or packets without change-detection events.
    pub other: u64,
}

/// Reads a whole recording and summarises it.
pub fn summarize(path: &Path, opts: &OpenOptions) -> Result<Summary, TraceError> {
    let mut r = Reader::open(path, opts)?;
    let mut batch = Vec::with_capacity(1 << 16);
    let (mut first, mut last, mut on, mut mx, mut my) = (None, 0u64, 0u64, 0u16, 0u16);
    while r.read_batch(&mut batch)? > 0 {
        if first.is_none() {
            first = Some(batch[0].t_us);
        }
        for e in &batch {
            on += e.p as u64;
            mx = mx.max(e.x);
            my = my.max(e.y);
        }
        last = batch[batch.len() - 1].t_us;
        batch.clear();
    }
    let st = r.stats();
    let t_first = first.unwrap_or(0);
    let duration = last.saturating_sub(t_first);
    let (width, height) = match r.geometry() {
        Some(g) => (g.width as u32, g.height as u32),
        None if st.events > 0 => (mx as u32 + 1, my as u32 + 1),
        None => (0, 0),
    };
    Ok(Summary {
        format: r.format().name().to_string(),
        width,
        height,
        events: st.events,
        t_first_us: t_first,
        t_last_us: last,
        duration_us: duration,
        on_fraction: if st.events > 0 {
            on as f64 / st.events as f64
        } else {
            0.0
        },
        rate_ev_per_s: if duration > 0 {
            st.events as f64 / (duration as f64 * 1e-6)
        } else {
            0.0
        },
        skipped: Problem::ALL
            .iter()
            .map(|p| (p.name().to_string(), st.problem(*p)))
            .collect(),
        other: st.other,
    })
}
