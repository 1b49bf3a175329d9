//! Shared body of the fuzz targets.

use std::path::Path;

use neurochip::trace::{Format, Geometry, OpenOptions, Reader};

/// Decodes `data` to the end twice: strict with the header's geometry, lenient with a
/// forced one. Errors are fine; panics, hangs and runaway memory are the findings.
pub fn drain(data: &[u8], format: Option<Format>) {
    for lenient in [false, true] {
        let opts = OpenOptions {
            format,
            geometry: lenient.then_some(Geometry {
                width: 1280,
                height: 720,
            }),
            lenient,
        };
        let Ok(mut r) = Reader::from_bytes(Path::new("fuzz.bin"), data.to_vec(), &opts) else {
            continue;
        };
        let mut batch = Vec::new();
        let mut last = 0u64;
        while let Ok(n) = r.read_batch(&mut batch) {
            if n == 0 {
                break;
            }
            for e in &batch {
                if let Some(g) = r.geometry() {
                    assert!(
                        e.x < g.width && e.y < g.height,
                        "event outside the geometry"
                    );
                }
                assert!(e.t_us >= last, "time went backwards in the output");
                assert!(e.p <= 1);
                last = e.t_us;
            }
            batch.clear();
        }
    }
}
