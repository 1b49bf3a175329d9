//! Writers: EVT 3.0 `.raw` and CSV.
//!
//! The EVT 3.0 writer keeps the decoder's state machine in mirror: it emits EVT_TIME_HIGH,
//! EVT_TIME_LOW and EVT_ADDR_Y only when they change, and packs runs of events that share
//! time, row and polarity, with rising columns within 12 of the run's start, into
//! VECT_BASE_X + VECT_12 words. Event order is kept exactly, so decoding what it wrote
//! gives back the same sequence.

use std::io::{self, Write};

use super::{Event, Geometry};

/// Largest step between two EVT_TIME_HIGH words the decoder can follow across a wrap
/// (it treats a drop of half the 24-bit range as a wrap); keep well under it.
const MAX_HIGH_STEP_US: u64 = 1 << 22;

/// Streaming EVT 3.0 writer. Call [`Evt3Writer::finish`] to flush.
pub struct Evt3Writer<W: Write> {
    out: W,
    words: Vec<u16>,
    /// Pending events not yet encoded (one run at most).
    run: Vec<Event>,
    time_base_us: Option<u64>,
    t_high: Option<u64>,
    t: Option<u64>,
    y: Option<u16>,
    last_emitted_t: u64,
    geometry: Geometry,
}

impl<W: Write> Evt3Writer<W> {
    /// Writes the header. Timestamps must then come in non-decreasing order.
    pub fn new(mut out: W, geometry: Geometry) -> io::Result<Self> {
        writeln!(out, "% evt 3.0")?;
        writeln!(
            out,
            "% format EVT3;height={};width={}",
            geometry.height, geometry.width
        )?;
        writeln!(out, "% geometry {}x{}", geometry.width, geometry.height)?;
        writeln!(out, "% generator neurochip {}", env!("CARGO_PKG_VERSION"))?;
        Ok(Evt3Writer {
            out,
            words: Vec::with_capacity(1 << 16),
            run: Vec::with_capacity(16),
            time_base_us: None,
            t_high: None,
            t: None,
            y: None,
            last_emitted_t: 0,
            geometry,
        })
    }

    /// The geometry written in the header.
    pub fn geometry(&self) -> Geometry {
        self.geometry
    }

    /// Queues one event.
    pub fn push(&mut self, e: &Event) -> io::Result<()> {
        if e.t_us < self.last_emitted_t || self.run.last().is_some_and(|l| e.t_us < l.t_us) {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("EVT 3.0 writer: time goes back to {} us", e.t_us),
            ));
        }
        if e.x >= self.geometry.width || e.y >= self.geometry.height {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!(
                    "EVT 3.0 writer: event at x={} y={} outside {}",
                    e.x, e.y, self.geometry
                ),
            ));
        }
        if self.time_base_us.is_none() {
            // Times beyond the first 16.7 s cannot start an EVT 3.0 stream; the offset
            // goes into the header (openeb ignores the line, our reader adds it back).
            let base = e.t_us & !((1u64 << 24) - 1);
            self.time_base_us = Some(base);
            writeln!(self.out, "% neurochip_time_base_us {base}")?;
            self.last_emitted_t = base;
        }
        if let Some(first) = self.run.first() {
            let last = self.run[self.run.len() - 1];
            let fits = e.t_us == first.t_us
                && e.y == first.y
                && e.p == first.p
                && e.x > last.x
                && e.x < first.x.saturating_add(12);
            if !fits {
                self.flush_run();
            }
        }
        self.run.push(*e);
        if self.words.len() >= 1 << 15 {
            self.drain()?;
        }
        Ok(())
    }

    fn set_time(&mut self, t: u64) {
        let base = self.time_base_us.unwrap_or(0);
        let rel = t - base;
        let high = rel >> 12;
        if self.t_high != Some(high) {
            // Long gaps: intermediate TIME_HIGH words so the reader sees each wrap.
            let mut h = self.t_high.unwrap_or(0);
            while self.t_high.is_some() && (high - h) << 12 > MAX_HIGH_STEP_US {
                h += MAX_HIGH_STEP_US >> 12;
                self.words.push(0x8000 | (h & 0xfff) as u16);
            }
            self.words.push(0x8000 | (high & 0xfff) as u16);
            self.t_high = Some(high);
            self.t = None;
        }
        if self.t != Some(t) {
            self.words.push(0x6000 | (rel & 0xfff) as u16);
            self.t = Some(t);
        }
        self.last_emitted_t = t;
    }

    fn flush_run(&mut self) {
        if self.run.is_empty() {
            return;
        }
        let first = self.run[0];
        self.set_time(first.t_us);
        if self.y != Some(first.y) {
            self.words.push(first.y & 0x7ff);
            self.y = Some(first.y);
        }
        let pol = (first.p as u16 & 1) << 11;
        if self.run.len() >= 3 {
            let mut mask = 0u16;
            for e in &self.run {
                mask |= 1 << (e.x - first.x);
            }
            self.words.push(0x3000 | pol | (first.x & 0x7ff));
            self.words.push(0x4000 | mask);
        } else {
            for e in &self.run {
                self.words.push(0x2000 | pol | (e.x & 0x7ff));
            }
        }
        self.run.clear();
    }

    fn drain(&mut self) -> io::Result<()> {
        let mut bytes = Vec::with_capacity(self.words.len() * 2);
        for w in &self.words {
            bytes.extend_from_slice(&w.to_le_bytes());
        }
        self.words.clear();
        self.out.write_all(&bytes)
    }

    /// Encodes what is pending, flushes and returns the inner writer.
    pub fn finish(mut self) -> io::Result<W> {
        self.flush_run();
        if self.t_high.is_none() {
            // An empty stream still starts with a time base, as readers require.
            self.words.push(0x8000);
        }
        self.drain()?;
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Streaming CSV writer (`t_us,x,y,p`).
pub struct CsvWriter<W: Write> {
    out: W,
}

impl<W: Write> CsvWriter<W> {
    /// Writes the header line.
    pub fn new(mut out: W) -> io::Result<Self> {
        writeln!(out, "{}", super::csv::HEADER)?;
        Ok(CsvWriter { out })
    }

    /// Writes one event.
    pub fn push(&mut self, e: &Event) -> io::Result<()> {
        writeln!(self.out, "{},{},{},{}", e.t_us, e.x, e.y, e.p)
    }

    /// Flushes and returns the inner writer.
    pub fn finish(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trace::{OpenOptions, Reader};

    fn round_trip(events: &[Event]) -> Vec<Event> {
        let g = Geometry {
            width: 100,
            height: 50,
        };
        let mut w = Evt3Writer::new(Vec::new(), g).unwrap();
        for e in events {
            w.push(e).unwrap();
        }
        let bytes = w.finish().unwrap();
        let mut r = Reader::from_bytes("mem.raw".as_ref(), bytes, &OpenOptions::default()).unwrap();
        let mut out = Vec::new();
        while r.read_batch(&mut out).unwrap() > 0 {}
        out
    }

    #[test]
    fn long_gaps_late_starts_and_vectors_survive_a_round_trip() {
        let e = |t_us, x, y, p| Event { t_us, x, y, p };
        let events = vec![
            e(50_000_000, 1, 2, 1),
            e(50_000_000, 3, 2, 1),
            e(50_000_000, 4, 2, 1),
            e(50_000_000, 14, 2, 1), // vector run of 3, then a single
            e(50_000_000, 15, 2, 0),
            e(50_000_001, 99, 49, 0),
            e(90_000_000, 0, 0, 1), // gap of 40 s: two 24-bit wraps
            e(300_000_000, 7, 7, 1),
        ];
        assert_eq!(round_trip(&events), events);
        assert!(round_trip(&[]).is_empty());
    }

    #[test]
    fn the_writer_refuses_time_going_back_and_coordinates_outside() {
        let g = Geometry {
            width: 10,
            height: 10,
        };
        let mut w = Evt3Writer::new(Vec::new(), g).unwrap();
        w.push(&Event {
            t_us: 5,
            x: 1,
            y: 1,
            p: 1,
        })
        .unwrap();
        assert!(w
            .push(&Event {
                t_us: 4,
                x: 1,
                y: 1,
                p: 1
            })
            .is_err());
        assert!(w
            .push(&Event {
                t_us: 6,
                x: 10,
                y: 1,
                p: 1
            })
            .is_err());
    }
}
