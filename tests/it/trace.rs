//! `neurochip trace` / `neurochip synth` and the trace library: real recordings, bad input,
//! round trips, determinism, framing.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use neurochip::trace::framing::{Framer, FramerConfig, Roi};
use neurochip::trace::{Event, Format, Geometry, OpenOptions, Problem, Reader, TraceError};

const EVENTS_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/events");

fn recording(name: &str) -> Option<PathBuf> {
    let p = Path::new(EVENTS_DIR).join(name);
    if p.exists() {
        Some(p)
    } else {
        println!("skipping: {} is absent", p.display());
        None
    }
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_neurochip"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("run neurochip")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("neurochip-it-trace-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn read_all(path: &Path, opts: &OpenOptions) -> Result<(Vec<Event>, Reader), TraceError> {
    let mut r = Reader::open(path, opts)?;
    let mut all = Vec::new();
    while r.read_batch(&mut all)? > 0 {}
    Ok((all, r))
}

#[test]
fn trace_evt3_and_dat_of_one_recording_agree_up_to_a_constant_time_offset() {
    let (Some(evt3), Some(dat)) = (
        recording("evk4_imx636_evt3.raw"),
        recording("evk4_imx636_same_recording.dat"),
    ) else {
        return;
    };
    let (a, ra) = read_all(&evt3, &OpenOptions::default()).unwrap();
    let (b, rb) = read_all(&dat, &OpenOptions::default()).unwrap();
    assert_eq!(ra.format(), Format::Evt3);
    assert_eq!(rb.format(), Format::Dat);
    assert_eq!(ra.geometry(), Some(Geometry::EVK4));
    assert_eq!(rb.geometry(), Some(Geometry::EVK4));
    assert!(a.len() > 1_000_000, "{} events", a.len());
    assert_eq!(a.len(), b.len());
    let offset = a[0].t_us as i64 - b[0].t_us as i64;
    for (i, (ea, eb)) in a.iter().zip(&b).enumerate() {
        assert_eq!((ea.x, ea.y, ea.p), (eb.x, eb.y, eb.p), "event {i}");
        assert_eq!(
            ea.t_us as i64 - eb.t_us as i64,
            offset,
            "time offset at event {i}"
        );
    }
    // The EVT 3.0 file crosses a 24-bit time wrap: times must still rise.
    assert!(a.windows(2).all(|w| w[0].t_us <= w[1].t_us));
    assert!(a[a.len() - 1].t_us > 1 << 24);
}

#[test]
fn trace_evt2_gen3_decodes_plausibly_with_geometry_from_the_plugin_name() {
    let Some(p) = recording("gen3_640x480_evt2.raw") else {
        return;
    };
    let (ev, r) = read_all(&p, &OpenOptions::default()).unwrap();
    assert_eq!(r.format(), Format::Evt2);
    assert_eq!(
        r.geometry(),
        Some(Geometry {
            width: 640,
            height: 480
        })
    );
    assert!(
        (400_000..700_000).contains(&ev.len()),
        "{} events",
        ev.len()
    );
    let span = ev[ev.len() - 1].t_us - ev[0].t_us;
    assert!((50_000..200_000).contains(&span), "span {span} us");
    let rate = ev.len() as f64 / (span as f64 * 1e-6);
    assert!((1e6..5e7).contains(&rate), "rate {rate}");
    let on = ev.iter().filter(|e| e.p == 1).count() as f64 / ev.len() as f64;
    assert!((0.1..0.9).contains(&on), "on fraction {on}");
    assert!(ev.iter().any(|e| e.x > 320) && ev.iter().any(|e| e.y > 240));
}

#[test]
fn trace_aedat4_davis346_decodes_plausibly_and_counts_other_packets() {
    let Some(p) = recording("davis346.aedat4") else {
        return;
    };
    let (ev, r) = read_all(&p, &OpenOptions::default()).unwrap();
    assert_eq!(r.format(), Format::Aedat4);
    assert_eq!(
        r.geometry(),
        Some(Geometry {
            width: 346,
            height: 260
        })
    );
    assert!(ev.len() > 10_000, "{} events", ev.len());
    assert!(
        r.stats().other > 0,
        "frames/IMU/trigger packets are counted"
    );
    let span = ev[ev.len() - 1].t_us - ev[0].t_us;
    assert!((1_000_000..5_000_000).contains(&span), "span {span} us");
    assert!(ev.iter().all(|e| e.x < 346 && e.y < 260));
    let on = ev.iter().filter(|e| e.p == 1).count() as f64 / ev.len() as f64;
    assert!((0.1..0.9).contains(&on), "on fraction {on}");
}

#[test]
fn trace_info_json_has_the_required_keys() {
    let Some(p) = recording("evk4_imx636_evt3.raw") else {
        return;
    };
    let out = run(&["trace", "info", p.to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["format"], "evt3");
    assert_eq!(v["width"], 1280);
    assert_eq!(v["height"], 720);
    assert!(v["events"].as_u64().unwrap() > 1_000_000);
    assert!(v["t_last_us"].as_u64().unwrap() > v["t_first_us"].as_u64().unwrap());
    assert!(v["duration_us"].as_u64().is_some());
    assert!(v["on_fraction"].as_f64().is_some());
    assert!(v["rate_ev_per_s"].as_f64().is_some());
    let text = run(&["trace", "info", p.to_str().unwrap()]);
    assert!(text.status.success());
    assert!(String::from_utf8_lossy(&text.stdout).contains("evt3"));
}

#[test]
fn trace_geometry_can_be_forced_and_missing_geometry_is_a_clear_error() {
    let d = tmpdir("geom");
    let f = d.join("nogeo.raw");
    let mut bytes = b"% evt 3.0\n".to_vec();
    for w in [0x8000u16, 0x0005, 0x6001, 0x2003] {
        bytes.extend_from_slice(&w.to_le_bytes());
    }
    std::fs::write(&f, &bytes).unwrap();
    let out = run(&["trace", "info", f.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--geometry"));
    let out = run(&[
        "trace",
        "info",
        f.to_str().unwrap(),
        "--geometry",
        "16x8",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (v["width"].as_u64(), v["events"].as_u64()),
        (Some(16), Some(1))
    );
    // A forced format wins over detection.
    let out = run(&[
        "trace",
        "info",
        f.to_str().unwrap(),
        "--format",
        "evt2",
        "--geometry",
        "16x8",
    ]);
    assert_eq!(out.status.code(), Some(2));
}

// ---- bad input: one generator per format, five problems each ----

const W: u16 = 64;
const H: u16 = 48;

fn evt3(words: &[u16]) -> Vec<u8> {
    let mut b = b"% evt 3.0\n% geometry 64x48\n".to_vec();
    for w in words {
        b.extend_from_slice(&w.to_le_bytes());
    }
    b
}
fn evt3_hdr() -> usize {
    b"% evt 3.0\n% geometry 64x48\n".len()
}

fn evt2(words: &[u32]) -> Vec<u8> {
    let mut b = b"% evt 2.0\n% format EVT2;width=64;height=48\n".to_vec();
    for w in words {
        b.extend_from_slice(&w.to_le_bytes());
    }
    b
}
fn evt2_hdr() -> usize {
    b"% evt 2.0\n% format EVT2;width=64;height=48\n".len()
}
fn cd2(p: u32, ts: u32, x: u32, y: u32) -> u32 {
    (p << 28) | (ts << 22) | (x << 11) | y
}

fn evt21(words: &[u64]) -> Vec<u8> {
    let mut b = b"% evt 2.1\n% geometry 64x48\n".to_vec();
    for w in words {
        b.extend_from_slice(&w.to_le_bytes());
    }
    b
}
fn evt21_hdr() -> usize {
    b"% evt 2.1\n% geometry 64x48\n".len()
}
fn cd21(p: u64, ts: u64, x: u64, y: u64, mask: u32) -> u64 {
    (p << 60) | (ts << 54) | (x << 43) | (y << 32) | mask as u64
}
const TH21: u64 = 0x8 << 60;

fn dat(records: &[(u32, u32)], type_size: [u8; 2]) -> Vec<u8> {
    let mut b = b"% Width 64\n% Height 48\n% Version 2\n".to_vec();
    b.extend_from_slice(&type_size);
    for (t, w) in records {
        b.extend_from_slice(&t.to_le_bytes());
        b.extend_from_slice(&w.to_le_bytes());
    }
    b
}
fn dat_hdr() -> usize {
    b"% Width 64\n% Height 48\n% Version 2\n".len()
}
fn datw(x: u32, y: u32, p: u32) -> u32 {
    x | (y << 14) | (p << 28)
}

/// A minimal AEDAT 4.0 file: uncompressed, one polarity stream (id 0) of 64x48.
/// Returns the bytes and the offset of each packet.
/// One AEDAT packet: stream id and `(t, x, y, on)` events.
type Packet = (i32, Vec<(i64, i16, i16, u8)>);

fn aedat(packets: &[Packet]) -> (Vec<u8>, Vec<usize>) {
    let xml = format!(
        "<dv version=\"2.0\"><node name=\"outInfo\" path=\"/outInfo/\"><node name=\"0\" path=\"/outInfo/0/\">\
         <attr key=\"typeIdentifier\" type=\"string\">EVTS</attr><node name=\"info\" path=\"/outInfo/0/info/\">\
         <attr key=\"sizeX\" type=\"int\">{W}</attr><attr key=\"sizeY\" type=\"int\">{H}</attr></node></node></node></dv>"
    );
    let mut hdr = Vec::new();
    hdr.extend_from_slice(&16u32.to_le_bytes()); // root table at 16
    for v in [10u16, 12, 4, 0, 8] {
        hdr.extend_from_slice(&v.to_le_bytes()); // vtable at 4
    }
    hdr.extend_from_slice(&[0, 0]);
    hdr.extend_from_slice(&12i32.to_le_bytes()); // table: vtable is 12 bytes back
    hdr.extend_from_slice(&0i32.to_le_bytes()); // compression NONE
    hdr.extend_from_slice(&8u32.to_le_bytes()); // infoNode string at 24 + 8
    hdr.extend_from_slice(&[0; 4]);
    hdr.extend_from_slice(&(xml.len() as u32).to_le_bytes());
    hdr.extend_from_slice(xml.as_bytes());
    hdr.push(0);
    let mut b = b"#!AER-DAT4.0\r\n".to_vec();
    b.extend_from_slice(&(hdr.len() as u32).to_le_bytes());
    b.extend_from_slice(&hdr);
    let mut offsets = Vec::new();
    for (id, evs) in packets {
        let mut fb = Vec::new();
        fb.extend_from_slice(&12u32.to_le_bytes());
        for v in [6u16, 8, 4] {
            fb.extend_from_slice(&v.to_le_bytes());
        }
        fb.extend_from_slice(&[0, 0]);
        fb.extend_from_slice(&8i32.to_le_bytes());
        fb.extend_from_slice(&4u32.to_le_bytes());
        fb.extend_from_slice(&(evs.len() as u32).to_le_bytes());
        for &(t, x, y, on) in evs {
            fb.extend_from_slice(&t.to_le_bytes());
            fb.extend_from_slice(&x.to_le_bytes());
            fb.extend_from_slice(&y.to_le_bytes());
            fb.extend_from_slice(&[on, 0, 0, 0]);
        }
        let mut pkt = (fb.len() as u32).to_le_bytes().to_vec();
        pkt.extend_from_slice(&fb);
        offsets.push(b.len());
        b.extend_from_slice(&id.to_le_bytes());
        b.extend_from_slice(&(pkt.len() as u32).to_le_bytes());
        b.extend_from_slice(&pkt);
    }
    (b, offsets)
}

/// (file name, extra CLI args, bytes, expected problem, expected byte offset)
type Case = (&'static str, Vec<&'static str>, Vec<u8>, Problem, usize);

fn bad_cases() -> Vec<Case> {
    let mut v: Vec<Case> = Vec::new();
    // EVT 3.0: TIME_HIGH 1, ADDR_Y 5, TIME_LOW 10, ADDR_X 3.
    let good3 = [0x8001u16, 0x0005, 0x600a, 0x2003];
    let h3 = evt3_hdr();
    let mut t = evt3(&good3);
    t.push(0x42);
    v.push(("evt3_trunc.raw", vec![], t, Problem::Truncated, h3 + 8));
    v.push((
        "evt3_corrupt.raw",
        vec![],
        evt3(&[0x8001, 0x0005, 0x9abc, 0x2003]),
        Problem::CorruptWord,
        h3 + 4,
    ));
    v.push((
        "evt3_range.raw",
        vec![],
        evt3(&[0x8001, 0x0005, 0x600a, 0x2000 | 100]),
        Problem::OutOfRange,
        h3 + 6,
    ));
    v.push((
        "evt3_back.raw",
        vec![],
        evt3(&[0x8001, 0x0005, 0x600a, 0x2003, 0x6005, 0x2004]),
        Problem::TimeBackwards,
        h3 + 8,
    ));
    v.push((
        "evt3_garbage.raw",
        vec![],
        evt3(&[0x2003, 0x8001, 0x0005, 0x2003]),
        Problem::GarbageAfterHeader,
        h3,
    ));
    // EVT 2.0.
    let h2 = evt2_hdr();
    let th = 0x8000_0001u32;
    let mut t = evt2(&[th, cd2(1, 3, 2, 3)]);
    t.extend_from_slice(&[1, 2]);
    v.push(("evt2_trunc.raw", vec![], t, Problem::Truncated, h2 + 8));
    v.push((
        "evt2_corrupt.raw",
        vec![],
        evt2(&[th, 0x5000_0000, cd2(1, 3, 2, 3)]),
        Problem::CorruptWord,
        h2 + 4,
    ));
    v.push((
        "evt2_range.raw",
        vec![],
        evt2(&[th, cd2(0, 3, 100, 3)]),
        Problem::OutOfRange,
        h2 + 4,
    ));
    v.push((
        "evt2_back.raw",
        vec![],
        evt2(&[th, cd2(1, 9, 2, 3), cd2(1, 4, 2, 3)]),
        Problem::TimeBackwards,
        h2 + 8,
    ));
    v.push((
        "evt2_garbage.raw",
        vec![],
        evt2(&[cd2(1, 3, 2, 3), th]),
        Problem::GarbageAfterHeader,
        h2,
    ));
    // EVT 2.1.
    let h21 = evt21_hdr();
    let th21 = TH21 | (1 << 32);
    let mut t = evt21(&[th21, cd21(1, 3, 0, 3, 0b1011)]);
    t.extend_from_slice(&[1, 2, 3]);
    v.push(("evt21_trunc.raw", vec![], t, Problem::Truncated, h21 + 16));
    v.push((
        "evt21_corrupt.raw",
        vec![],
        evt21(&[th21, 0x5 << 60]),
        Problem::CorruptWord,
        h21 + 8,
    ));
    v.push((
        "evt21_range.raw",
        vec![],
        evt21(&[th21, cd21(1, 3, 48, 3, 1 << 31)]),
        Problem::OutOfRange,
        h21 + 8,
    ));
    v.push((
        "evt21_back.raw",
        vec![],
        evt21(&[th21, cd21(1, 9, 0, 3, 1), cd21(0, 2, 0, 3, 1)]),
        Problem::TimeBackwards,
        h21 + 16,
    ));
    v.push((
        "evt21_garbage.raw",
        vec![],
        evt21(&[cd21(1, 3, 0, 3, 1), th21]),
        Problem::GarbageAfterHeader,
        h21,
    ));
    // Legacy .dat.
    let hd = dat_hdr();
    let ok = [(10u32, datw(1, 2, 1)), (12, datw(3, 4, 0))];
    let mut t = dat(&ok, [0x0c, 8]);
    t.extend_from_slice(&[1, 2, 3]);
    v.push(("dat_trunc.dat", vec![], t, Problem::Truncated, hd + 2 + 16));
    v.push((
        "dat_corrupt.dat",
        vec![],
        dat(&[ok[0], (12, datw(3, 4, 7))], [0x0c, 8]),
        Problem::CorruptWord,
        hd + 2 + 8,
    ));
    v.push((
        "dat_range.dat",
        vec![],
        dat(&[ok[0], (12, datw(3, 99, 0))], [0x0c, 8]),
        Problem::OutOfRange,
        hd + 2 + 8,
    ));
    v.push((
        "dat_back.dat",
        vec![],
        dat(&[ok[0], (5, datw(3, 4, 0))], [0x0c, 8]),
        Problem::TimeBackwards,
        hd + 2 + 8,
    ));
    v.push((
        "dat_garbage.dat",
        vec![],
        dat(&ok, [b'h', b'i']),
        Problem::GarbageAfterHeader,
        hd,
    ));
    // CSV (geometry given on the command line).
    let g = vec!["--geometry", "64x48"];
    let head = "t_us,x,y,p\n1,2,3,1\n";
    let csv = |rest: &str| format!("{head}{rest}").into_bytes();
    v.push((
        "csv_trunc.csv",
        g.clone(),
        csv("5,2"),
        Problem::Truncated,
        head.len(),
    ));
    v.push((
        "csv_corrupt.csv",
        g.clone(),
        csv("5,2,3,1\n6,x,3,1\n"),
        Problem::CorruptWord,
        head.len() + 8,
    ));
    v.push((
        "csv_range.csv",
        g.clone(),
        csv("5,200,3,1\n"),
        Problem::OutOfRange,
        head.len(),
    ));
    v.push((
        "csv_back.csv",
        g.clone(),
        csv("0,2,3,1\n"),
        Problem::TimeBackwards,
        head.len(),
    ));
    v.push((
        "csv_garbage.csv",
        g.clone(),
        b"t_us,x,y,p\nhello world\n1,2,3,1\n".to_vec(),
        Problem::GarbageAfterHeader,
        11,
    ));
    // AEDAT 4.0.
    let good_pkt = vec![(100i64, 1i16, 2i16, 1u8), (101, 3, 4, 0)];
    let (mut t, offs) = aedat(&[(0, good_pkt.clone()), (0, good_pkt.clone())]);
    t.truncate(t.len() - 5);
    v.push(("aedat_trunc.aedat4", vec![], t, Problem::Truncated, offs[1]));
    let (t, offs) = aedat(&[(0, good_pkt.clone()), (0, vec![(200, 1, 2, 7)])]);
    v.push((
        "aedat_corrupt.aedat4",
        vec![],
        t,
        Problem::CorruptWord,
        offs[1],
    ));
    let (t, offs) = aedat(&[(0, good_pkt.clone()), (0, vec![(200, 64, 2, 1)])]);
    v.push((
        "aedat_range.aedat4",
        vec![],
        t,
        Problem::OutOfRange,
        offs[1],
    ));
    let (t, offs) = aedat(&[(0, good_pkt.clone()), (0, vec![(50, 1, 2, 1)])]);
    v.push((
        "aedat_back.aedat4",
        vec![],
        t,
        Problem::TimeBackwards,
        offs[1],
    ));
    let (t, offs) = aedat(&[(99, good_pkt.clone()), (0, good_pkt)]);
    v.push((
        "aedat_garbage.aedat4",
        vec![],
        t,
        Problem::GarbageAfterHeader,
        offs[0],
    ));
    v
}

#[test]
fn trace_bad_input_is_an_error_with_file_and_offset_and_lenient_counts_it() {
    let d = tmpdir("bad");
    let cases = bad_cases();
    // Every reader gets all five problems.
    for fmt in ["evt3", "evt2", "evt21", "dat", "csv", "aedat"] {
        let n = cases
            .iter()
            .filter(|c| c.0.starts_with(&format!("{fmt}_")))
            .count();
        assert_eq!(n, 5, "{fmt}");
    }
    for (name, extra, bytes, problem, offset) in cases {
        let f = d.join(name);
        std::fs::write(&f, &bytes).unwrap();
        let fs = f.to_str().unwrap();
        let mut args = vec!["trace", "info", fs];
        args.extend(extra.iter().copied());
        let out = run(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(
            out.status.code(),
            Some(2),
            "{name}: strict must fail: {err}"
        );
        assert!(err.contains(fs), "{name}: error names the file: {err}");
        assert!(
            err.contains(&format!("at byte {offset}:")),
            "{name}: offset {offset}: {err}"
        );
        assert!(err.contains(problem.name()), "{name}: {problem}: {err}");
        // Same through the library.
        let opts = OpenOptions {
            geometry: Some(Geometry {
                width: W,
                height: H,
            }),
            ..OpenOptions::default()
        };
        let e = read_all(&f, &opts)
            .err()
            .unwrap_or_else(|| panic!("{name}: library accepted it"));
        assert_eq!(
            (e.problem(), e.offset()),
            (Some(problem), offset as u64),
            "{name}: {e}"
        );

        args.extend(["--lenient", "--json"]);
        let out = run(&args);
        assert!(
            out.status.success(),
            "{name}: lenient: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert!(
            v["skipped"][problem.name()].as_u64().unwrap() >= 1,
            "{name}: {v}"
        );
    }
}

#[test]
fn trace_evt21_vectors_expand_to_one_event_per_mask_bit() {
    let d = tmpdir("evt21");
    let f = d.join("v.raw");
    let bytes = evt21(&[
        TH21 | (2 << 32),
        cd21(1, 5, 32, 7, 0b1000_0101),
        cd21(0, 6, 0, 8, 1 << 31),
    ]);
    std::fs::write(&f, bytes).unwrap();
    let (ev, _) = read_all(&f, &OpenOptions::default()).unwrap();
    let t0 = 2 << 6;
    let want = [
        (t0 + 5, 32, 7, 1),
        (t0 + 5, 34, 7, 1),
        (t0 + 5, 39, 7, 1),
        (t0 + 6, 31, 8, 0),
    ];
    let got: Vec<_> = ev.iter().map(|e| (e.t_us, e.x, e.y, e.p)).collect();
    assert_eq!(got, want);
}

#[test]
fn trace_evt3_vectors_and_time_high_wrap() {
    let d = tmpdir("evt3v");
    let f = d.join("v.raw");
    // Base x 10 ON, VECT_12 bits 0 and 11, VECT_8 bit 1; then TIME_HIGH wraps 0xfff -> 0x000.
    let words = [
        0x8fffu16,
        0x0003,
        0x6002,
        0x3800 | 10,
        0x4801,
        0x5002,
        0x8000,
        0x6001,
        0x2000 | 5,
    ];
    std::fs::write(&f, evt3(&words)).unwrap();
    let (ev, _) = read_all(&f, &OpenOptions::default()).unwrap();
    let t0 = (0xfffu64 << 12) + 2;
    let got: Vec<_> = ev.iter().map(|e| (e.t_us, e.x, e.y, e.p)).collect();
    assert_eq!(
        got,
        [
            (t0, 10, 3, 1),
            (t0, 21, 3, 1),
            (t0, 23, 3, 1),
            ((1 << 24) + 1, 5, 3, 0)
        ]
    );
}

#[test]
fn trace_convert_round_trips_evt3_csv_evt3_csv_identically() {
    let d = tmpdir("roundtrip");
    let src = match recording("evk4_imx636_evt3.raw") {
        Some(p) => p,
        None => {
            let p = d.join("synth.raw");
            let out = run(&[
                "synth",
                "-o",
                p.to_str().unwrap(),
                "--duration-s",
                "0.05",
                "--geometry",
                "320x240",
            ]);
            assert!(out.status.success());
            p
        }
    };
    let (c1, e2, c2) = (d.join("a.csv"), d.join("b.raw"), d.join("c.csv"));
    for (from, to, fmt) in [(&src, &c1, "csv"), (&c1, &e2, "evt3"), (&e2, &c2, "csv")] {
        let out = run(&[
            "trace",
            "convert",
            from.to_str().unwrap(),
            "--to",
            fmt,
            "-o",
            to.to_str().unwrap(),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let (a, b) = (std::fs::read(&c1).unwrap(), std::fs::read(&c2).unwrap());
    assert!(a.starts_with(b"t_us,x,y,p\n"));
    assert!(a == b, "CSV differs after the EVT 3.0 round trip");
    let (orig, _) = read_all(&src, &OpenOptions::default()).unwrap();
    let (again, _) = read_all(&e2, &OpenOptions::default()).unwrap();
    assert_eq!(orig, again);
}

#[test]
fn trace_synth_is_deterministic_and_seeded() {
    let d = tmpdir("synth");
    let gen = |name: &str, seed: &str| {
        let p = d.join(name);
        let out = run(&[
            "synth",
            "-o",
            p.to_str().unwrap(),
            "--seed",
            seed,
            "--duration-s",
            "0.08",
            "--flights",
            "1",
            "--geometry",
            "320x240",
            "--clutter",
            "1",
            "--focal-mm",
            "4",
            "--distance-m",
            "1.5",
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let gt = d.join(name.replace(".raw", "_gt.csv"));
        (std::fs::read(&p).unwrap(), std::fs::read(gt).unwrap(), p)
    };
    let (a, ga, pa) = gen("a.raw", "7");
    let (b, gb, _) = gen("b.raw", "7");
    let (c, _, _) = gen("c.raw", "8");
    assert!(a == b && ga == gb, "same seed, same bytes");
    assert!(a != c, "another seed, other bytes");
    let (ev, r) = read_all(&pa, &OpenOptions::default()).unwrap();
    assert_eq!(
        r.geometry(),
        Some(Geometry {
            width: 320,
            height: 240
        })
    );
    assert!(ev.len() > 1000, "{} events", ev.len());
    let gt = String::from_utf8(ga).unwrap();
    assert!(gt.starts_with("t_us,x_px,y_px,radius_px,visible,flight\n"));
    assert_eq!(gt.lines().count(), 1 + 81, "a row every ms from 0 to 80 ms");
    assert!(
        gt.lines().any(|l| l.ends_with(",1,0")),
        "the ball is visible at some point"
    );
}

fn ev(t_us: u64, x: u16, y: u16) -> Event {
    Event { t_us, x, y, p: 1 }
}

#[test]
fn trace_framing_on_a_hand_made_event_list() {
    let g = Geometry {
        width: 200,
        height: 100,
    };
    let cfg = FramerConfig {
        window_us: 1000,
        size: 8,
        geometry: g,
        start_center: (100.0, 50.0),
        t_start_us: None,
    };
    let mut framer = Framer::new(cfg);
    assert_eq!(
        framer.roi(),
        Roi {
            x0: 96,
            y0: 46,
            size: 8
        }
    );
    let events = [
        ev(5000, 96, 46),  // window 0, top-left pixel
        ev(5001, 96, 46),  // same pixel again: still 1
        ev(5999, 103, 53), // bottom-right pixel
        ev(5500, 150, 50), // outside the ROI
        ev(7200, 199, 99), // window 2 (window 1 empty); ROI moved to the corner
    ];
    let mut frames = Vec::new();
    framer.push_events(&events, |f| {
        frames.push(f.clone());
        // After the first frame, the ball "is" at the bottom-right corner: clamp there.
        (f.index == 0).then_some((1000.0, 1000.0))
    });
    framer.finish(|f| {
        frames.push(f.clone());
        None
    });
    assert_eq!(frames.len(), 3);
    let f0 = &frames[0];
    assert_eq!((f0.index, f0.t_start_us, f0.events), (0, 5000, 3));
    assert_eq!(f0.pixels[0], 1);
    assert_eq!(f0.pixels[63], 1);
    assert_eq!(f0.set_pixels(), 2);
    let f1 = &frames[1];
    assert_eq!((f1.t_start_us, f1.set_pixels()), (6000, 0));
    assert_eq!(
        f1.roi,
        Roi {
            x0: 192,
            y0: 92,
            size: 8
        }
    );
    let f2 = &frames[2];
    assert_eq!((f2.t_start_us, f2.set_pixels()), (7000, 1));
    assert_eq!(f2.pixels[63], 1);
    // Clamped at the top-left too.
    assert_eq!(
        Roi::centered(-50.0, 2.0, 8, g),
        Roi {
            x0: 0,
            y0: 0,
            size: 8
        }
    );
    framer.set_center(10.0, 10.0);
    assert_eq!(framer.center(), (10.0, 10.0));
}

#[test]
fn trace_frames_cli_writes_npy_following_the_ground_truth() {
    let d = tmpdir("frames");
    let raw = d.join("s.raw");
    let out = run(&[
        "synth",
        "-o",
        raw.to_str().unwrap(),
        "--duration-s",
        "0.06",
        "--flights",
        "1",
        "--geometry",
        "320x240",
        "--focal-mm",
        "4",
        "--distance-m",
        "1.5",
    ]);
    assert!(out.status.success());
    let npy = d.join("f.npy");
    let gt = format!("gt:{}", d.join("s_gt.csv").display());
    let out = run(&[
        "trace",
        "frames",
        raw.to_str().unwrap(),
        "-o",
        npy.to_str().unwrap(),
        "--follow",
        &gt,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let b = std::fs::read(&npy).unwrap();
    assert!(b.starts_with(b"\x93NUMPY\x01\x00"));
    let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
    let header = String::from_utf8_lossy(&b[10..10 + hlen]).into_owned();
    let n: usize = header
        .split('(')
        .nth(1)
        .unwrap()
        .split(',')
        .next()
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert!(
        header.contains("'|u1'") && header.contains(", 64, 64)"),
        "{header}"
    );
    assert!((55..=61).contains(&n), "{n} frames");
    assert_eq!(b.len(), 10 + hlen + n * 64 * 64);
    assert!(b[10 + hlen..].iter().all(|&v| v <= 1));
    let rois = std::fs::read_to_string(d.join("f.rois.csv")).unwrap();
    assert_eq!(rois.lines().count(), n + 1);
}

#[test]
fn trace_shipped_rally_is_what_the_documented_command_makes() {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("traces/rally.raw");
    let shipped_gt = Path::new(env!("CARGO_MANIFEST_DIR")).join("traces/rally_gt.csv");
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("traces/README.md"))
            .unwrap();
    assert!(readme.contains("--seed 2026 --duration-s 3 --flights 4 --clutter 2"));
    let d = tmpdir("rally");
    let (raw, gt) = (d.join("rally.raw"), d.join("rally_gt.csv"));
    let out = run(&[
        "synth",
        "-o",
        raw.to_str().unwrap(),
        "--gt",
        gt.to_str().unwrap(),
        "--seed",
        "2026",
        "--duration-s",
        "3",
        "--flights",
        "4",
        "--clutter",
        "2",
        "--shot-noise-hz",
        "0.03",
        "--leak-hz",
        "0.03",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        std::fs::metadata(&shipped).unwrap().len() <= 5 << 20,
        "at most 5 MB"
    );
    assert!(
        std::fs::read(&raw).unwrap() == std::fs::read(&shipped).unwrap()
            && std::fs::read(&gt).unwrap() == std::fs::read(&shipped_gt).unwrap(),
        "traces/rally.raw is stale: regenerate it with the command in traces/README.md"
    );
}

#[test]
fn trace_every_real_recording_survives_the_evt3_writer() {
    use neurochip::trace::writer::Evt3Writer;
    for name in [
        "gen3_640x480_evt2.raw",
        "davis346.aedat4",
        "evk4_imx636_same_recording.dat",
    ] {
        let Some(p) = recording(name) else {
            continue;
        };
        let (events, r) = read_all(&p, &OpenOptions::default()).unwrap();
        let mut w = Evt3Writer::new(Vec::new(), r.geometry().unwrap()).unwrap();
        for e in &events {
            w.push(e).unwrap();
        }
        let bytes = w.finish().unwrap();
        let mut back = Reader::from_bytes(Path::new(name), bytes, &OpenOptions::default()).unwrap();
        let mut again = Vec::new();
        while back.read_batch(&mut again).unwrap() > 0 {}
        assert_eq!(back.geometry(), r.geometry(), "{name}");
        assert!(again == events, "{name}: events differ after EVT 3.0");
    }
}

mod prop {
    use super::*;
    use neurochip::trace::writer::{CsvWriter, Evt3Writer};
    use proptest::prelude::*;

    /// Time steps (mostly small, sometimes across one or more 24-bit wraps), coordinates
    /// and polarities inside a 64x48 sensor.
    fn events() -> impl Strategy<Value = Vec<Event>> {
        let step = prop_oneof![
            8 => 0u64..3,
            3 => 0u64..5000,
            1 => 0u64..(1 << 26),
        ];
        proptest::collection::vec((step, 0u16..W, 0u16..H, 0u8..2), 0..300).prop_map(|v| {
            let mut t = 0;
            v.into_iter()
                .map(|(dt, x, y, p)| {
                    t += dt;
                    Event { t_us: t, x, y, p }
                })
                .collect()
        })
    }

    fn decode(bytes: Vec<u8>, name: &str) -> Vec<Event> {
        let opts = OpenOptions {
            geometry: Some(Geometry {
                width: W,
                height: H,
            }),
            ..OpenOptions::default()
        };
        let mut r = Reader::from_bytes(Path::new(name), bytes, &opts).unwrap();
        let mut out = Vec::new();
        while r.read_batch(&mut out).unwrap() > 0 {}
        out
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]

        #[test]
        fn trace_evt3_and_csv_writers_round_trip_any_ordered_stream(ev in events()) {
            let mut w = Evt3Writer::new(Vec::new(), Geometry { width: W, height: H }).unwrap();
            for e in &ev {
                w.push(e).unwrap();
            }
            prop_assert_eq!(&decode(w.finish().unwrap(), "p.raw"), &ev);
            let mut c = CsvWriter::new(Vec::new()).unwrap();
            for e in &ev {
                c.push(e).unwrap();
            }
            prop_assert_eq!(&decode(c.finish().unwrap(), "p.csv"), &ev);
        }
    }
}
