//! Ground-truth ball positions: the CSV that `neurochip synth` writes
//! (`t_us,x_px,y_px,radius_px,visible[,flight]`, one row per millisecond), or any file of
//! that shape for a labelled recording.

use std::path::{Path, PathBuf};

/// How far a label may lie from the middle of a 1 ms frame and still describe it: half the
/// frame. Millisecond labels always have one this close; a label further away describes
/// another frame, where the ball was elsewhere.
pub const MATCH_US: u64 = 500;

/// Where `neurochip synth` puts a recording's ground truth: beside it, `NAME_gt.csv`.
pub fn gt_beside(recording: &Path) -> PathBuf {
    let stem = recording
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "synth".into());
    recording.with_file_name(format!("{stem}_gt.csv"))
}

/// One labelled instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthRow {
    /// Time, us, in the recording's time base.
    pub t_us: u64,
    /// Ball centre, sensor pixels.
    pub x: f64,
    /// See [`Self::x`].
    pub y: f64,
    /// Whether the centre is on the sensor.
    pub visible: bool,
    /// Trajectory number (`-1` between flights); `None` when the file has no such column.
    pub flight: Option<i64>,
}

/// Why a ground-truth file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum TruthError {
    /// The file could not be read.
    #[error("cannot read {}: {reason}", file.display())]
    Io {
        /// The file.
        file: PathBuf,
        /// The error.
        reason: String,
    },
    /// A row is malformed.
    #[error("{}:{line}: expected t_us,x_px,y_px,radius_px,visible[,flight]: {reason}", file.display())]
    Row {
        /// The file.
        file: PathBuf,
        /// Line number, from 1.
        line: usize,
        /// What is wrong.
        reason: String,
    },
}

/// Ball positions over a recording, in time order.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// The rows, sorted by time.
    pub rows: Vec<TruthRow>,
}

impl GroundTruth {
    /// Reads a ground-truth CSV: `t_us,x_px,y_px` and optionally `radius_px`, `visible`
    /// (`0` or `1`; absent means visible) and `flight`. A first line that does not start
    /// with a number is a header.
    pub fn load(path: &Path) -> Result<GroundTruth, TruthError> {
        let text = std::fs::read_to_string(path).map_err(|e| TruthError::Io {
            file: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let mut rows: Vec<TruthRow> = Vec::new();
        let mut first = true;
        for (n, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            // The first six fields in place (no allocation a line: a long file's rows are
            // read on every run), and how many there are.
            let mut f = [""; 6];
            let mut nf = 0;
            // Cut at the commas' byte offsets (an ASCII comma is always a char boundary):
            // `split(',')`'s searcher cost more than the parsing.
            let mut start = 0;
            for end in line
                .bytes()
                .enumerate()
                .filter_map(|(i, b)| (b == b',').then_some(i))
                .chain([line.len()])
            {
                if let Some(slot) = f.get_mut(nf) {
                    *slot = line[start..end].trim();
                }
                nf += 1;
                start = end + 1;
            }
            let field = |i: usize| (i < nf).then(|| f[i]);
            if std::mem::take(&mut first) && f[0].parse::<u64>().is_err() {
                continue;
            }
            let bad = |reason: String| TruthError::Row {
                file: path.to_path_buf(),
                line: n + 1,
                reason,
            };
            if nf < 3 {
                return Err(bad(format!("{nf} fields")));
            }
            let num = |i: usize, what: &str| -> Result<f64, TruthError> {
                f[i].parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| bad(format!("{what} `{}` is not a finite number", f[i])))
            };
            let t_us: u64 = f[0]
                .parse()
                .map_err(|_| bad(format!("t_us `{}` is not a whole number", f[0])))?;
            if rows.last().is_some_and(|r| r.t_us > t_us) {
                return Err(bad(format!("time {t_us} goes back")));
            }
            if nf > 3 && !f[3].is_empty() {
                num(3, "radius_px")?;
            }
            let visible = match field(4) {
                None | Some("1") => true,
                Some("0") => false,
                Some(v) => return Err(bad(format!("visible `{v}` is neither 0 nor 1"))),
            };
            let flight = match field(5) {
                Some(s) => Some(
                    s.parse::<i64>()
                        .map_err(|_| bad(format!("flight `{s}` is not a whole number")))?,
                ),
                None => None,
            };
            rows.push(TruthRow {
                t_us,
                x: num(1, "x_px")?,
                y: num(2, "y_px")?,
                visible,
                flight,
            });
        }
        Ok(GroundTruth { rows })
    }

    /// The row nearest to time `t`, visible or not, if it lies within `max_gap_us` of `t`.
    pub fn nearest(&self, t: u64, max_gap_us: u64) -> Option<&TruthRow> {
        let i = self.rows.partition_point(|r| r.t_us < t);
        let near = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|j| self.rows.get(j))
            .min_by_key(|r| r.t_us.abs_diff(t))?;
        (near.t_us.abs_diff(t) <= max_gap_us).then_some(near)
    }

    /// The row nearest to time `t` if it shows the ball and lies within [`MATCH_US`] of `t`.
    pub fn row_at(&self, t: u64) -> Option<&TruthRow> {
        self.nearest(t, MATCH_US).filter(|r| r.visible)
    }

    /// The visible ball centre nearest to time `t` (within [`MATCH_US`]).
    pub fn at(&self, t: u64) -> Option<(f64, f64)> {
        self.row_at(t).map(|r| (r.x, r.y))
    }

    /// The first visible position.
    pub fn first_visible(&self) -> Option<(f64, f64)> {
        self.rows.iter().find(|r| r.visible).map(|r| (r.x, r.y))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str) -> Result<GroundTruth, TruthError> {
        // One file per call: the tests of this module run in parallel threads of one process.
        static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let p =
            std::env::temp_dir().join(format!("neurochip-truth-{}-{n}.csv", std::process::id()));
        std::fs::write(&p, text).unwrap();
        let r = GroundTruth::load(&p);
        let _ = std::fs::remove_file(&p);
        r
    }

    #[test]
    fn nearest_visible_row_within_half_a_frame() {
        let g = load("t_us,x_px,y_px,radius_px,visible,flight\n0,1,2,3,0,-1\n1000,10,20,3,1,0\n2000,11,21,3,1,0\n").unwrap();
        assert_eq!(g.at(0), None);
        assert_eq!(g.at(1400), Some((10.0, 20.0)));
        assert_eq!(g.at(1600), Some((11.0, 21.0)));
        assert_eq!(g.at(2500), Some((11.0, 21.0)));
        assert_eq!(g.at(2501), None);
        assert_eq!(g.row_at(2000).unwrap().flight, Some(0));
        assert_eq!(g.first_visible(), Some((10.0, 20.0)));
    }

    #[test]
    fn bad_rows_name_the_line() {
        let e = load("h\n0,1,2,3,1\n5,nan,2,3,1\n").unwrap_err().to_string();
        assert!(e.contains(":3:") && e.contains("x_px"), "{e}");
        let e = load("h\n10,1,2,3,1\n5,1,2,3,1\n").unwrap_err().to_string();
        assert!(e.contains(":3:") && e.contains("goes back"), "{e}");
        let e = load("h\n10,1\n").unwrap_err().to_string();
        assert!(e.contains(":2:"), "{e}");
        let e = load("h\n10,1,2,3,true\n").unwrap_err().to_string();
        assert!(e.contains(":2:") && e.contains("visible"), "{e}");
        let e = load("h\n10,1,2,inf,1\n").unwrap_err().to_string();
        assert!(e.contains("radius_px"), "{e}");
    }

    #[test]
    fn header_and_optional_columns() {
        // No header, three columns: every row counts, visible.
        let g = load("0,1,2\n1000,3,4\n").unwrap();
        assert_eq!(g.rows.len(), 2);
        assert!(g.rows.iter().all(|r| r.visible && r.flight.is_none()));
        assert_eq!(g.nearest(2500, 1000), None);
        assert_eq!(g.nearest(1900, 1000).map(|r| r.x), Some(3.0));
    }

    #[test]
    fn fields_are_cut_at_commas_trimmed_and_counted() {
        // Spaces around fields, an empty radius, columns past the sixth ignored, a trailing
        // comma (an empty seventh field) and a comma-free line.
        let g = load(" 0 , 1.5 ,2, ,0, 7 ,x,y\n1000,3,4,2,1,-2,\n").unwrap();
        let r: Vec<_> = g
            .rows
            .iter()
            .map(|r| (r.t_us, r.x, r.y, r.visible, r.flight))
            .collect();
        assert_eq!(
            r,
            [
                (0, 1.5, 2.0, false, Some(7)),
                (1000, 3.0, 4.0, true, Some(-2))
            ]
        );
        // The field count of a short row, and an empty trailing field that is one.
        let e = load("h\n10\n").unwrap_err().to_string();
        assert!(e.contains(":2:") && e.contains("1 fields"), "{e}");
        let e = load("h\n10,1,\n").unwrap_err().to_string();
        assert!(e.contains(":2:") && e.contains("y_px ``"), "{e}");
        let e = load("h\n10,1,2,3,\n").unwrap_err().to_string();
        assert!(e.contains(":2:") && e.contains("visible ``"), "{e}");
        let e = load("h\n10,1,2,3,1,\n").unwrap_err().to_string();
        assert!(e.contains(":2:") && e.contains("flight ``"), "{e}");
    }
}
