//! Decode throughput of every reader on the real recordings (when present), of EVT 3.0 on a
//! larger synthetic stream, of framing, and a memcpy as the memory-bandwidth ceiling.
//!
//! `cargo bench --bench trace`

use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use neurochip::trace::framing::{Framer, FramerConfig};
use neurochip::trace::writer::Evt3Writer;
use neurochip::trace::{Event, Geometry, OpenOptions, Reader};
use rand::{RngExt, SeedableRng};

const EVENTS_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/events");

fn drain(name: &Path, bytes: &[u8], opts: &OpenOptions, batch: &mut Vec<Event>) -> u64 {
    let mut r = Reader::from_bytes(name, bytes.to_vec(), opts).expect("open");
    let mut n = 0u64;
    loop {
        batch.clear();
        let k = r.read_batch(batch).expect("decode");
        if k == 0 {
            break;
        }
        n += k as u64;
        black_box(&batch[k - 1]);
    }
    n
}

/// About `n` events of a dense scene: bursts of rows with clustered columns, as a moving
/// edge makes, so the writer uses both single events and vectors.
fn synthetic(n: usize) -> (Vec<u8>, Vec<Event>) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    let g = Geometry::EVK4;
    let mut events = Vec::with_capacity(n);
    let mut t = 0u64;
    while events.len() < n {
        t += 1;
        let rows = rng.random_range(1..8u16);
        for _ in 0..rows {
            let y = rng.random_range(0..g.height);
            let x0 = rng.random_range(0..g.width - 24);
            let mut x = x0;
            let p = rng.random_range(0..2u8);
            for _ in 0..rng.random_range(1..10) {
                x += rng.random_range(1..3u16);
                events.push(Event { t_us: t, x, y, p });
            }
        }
    }
    let mut w = Evt3Writer::new(Vec::new(), g).unwrap();
    for e in &events {
        w.push(e).unwrap();
    }
    (w.finish().unwrap(), events)
}

fn decode(c: &mut Criterion) {
    let mut g = c.benchmark_group("decode");
    g.warm_up_time(Duration::from_secs(1));
    g.measurement_time(Duration::from_secs(3));
    g.sample_size(10);
    let mut batch = Vec::with_capacity(1 << 20);
    for (file, label) in [
        ("evk4_imx636_evt3.raw", "evk4_evt3"),
        ("evk4_imx636_same_recording.dat", "evk4_dat"),
        ("gen3_640x480_evt2.raw", "gen3_evt2"),
        ("davis346.aedat4", "davis346_aedat4"),
    ] {
        let p = Path::new(EVENTS_DIR).join(file);
        let Ok(bytes) = std::fs::read(&p) else {
            eprintln!("skipping {label}: {} is absent", p.display());
            continue;
        };
        let opts = OpenOptions::default();
        let n = drain(&p, &bytes, &opts, &mut batch);
        g.throughput(Throughput::Elements(n));
        g.bench_function(label, |b| b.iter(|| drain(&p, &bytes, &opts, &mut batch)));
    }
    let (bytes, events) = synthetic(20_000_000);
    let name = Path::new("synthetic.raw");
    let opts = OpenOptions::default();
    let n = drain(name, &bytes, &opts, &mut batch);
    assert_eq!(n as usize, events.len());
    g.throughput(Throughput::Elements(n));
    g.bench_function("synthetic_evt3_20M", |b| {
        b.iter(|| drain(name, &bytes, &opts, &mut batch))
    });
    g.finish();

    let mut g = c.benchmark_group("framing");
    g.warm_up_time(Duration::from_secs(1));
    g.measurement_time(Duration::from_secs(3));
    g.sample_size(10);
    let slice = &events[..5_000_000];
    g.throughput(Throughput::Elements(slice.len() as u64));
    g.bench_function("framer_1ms_64x64_5M", |b| {
        b.iter(|| {
            let mut f = Framer::new(FramerConfig::default());
            let mut set = 0usize;
            f.push_events(slice, |fr| {
                set += fr.events as usize;
                fr.centroid()
            });
            black_box(set)
        })
    });
    g.finish();

    let mut g = c.benchmark_group("memory");
    g.warm_up_time(Duration::from_secs(1));
    g.measurement_time(Duration::from_secs(3));
    g.sample_size(10);
    let src = vec![1u8; 256 << 20];
    let mut dst = vec![0u8; 256 << 20];
    // Bytes read + bytes written: the traffic a decoder streaming from RAM competes with.
    g.throughput(Throughput::Bytes(2 * src.len() as u64));
    g.bench_function("memcpy_256MiB_read_plus_write", |b| {
        b.iter(|| {
            dst.copy_from_slice(&src);
            black_box(&dst);
        })
    });
    g.finish();
}

criterion_group!(benches, decode);
criterion_main!(benches);
