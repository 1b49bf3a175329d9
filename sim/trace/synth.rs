//! Synthetic table-tennis ball flights seen by an event camera, with ground truth.
//!
//! The scene: ballistic flights (gravity, one table bounce with restitution 0.85) launched at
//! about [`SynthConfig::speed_m_s`] across a plane [`SynthConfig::distance_m`] in front of a
//! pinhole camera (focal length [`SynthConfig::focal_mm`], 4.86 um pixels, the EVK4's
//! 1280x720 by default), in front of a static textured background, with optional slow
//! low-contrast clutter blobs. The ball is rendered as an anti-aliased disc.
//!
//! The pixel model follows v2e / ESIM: each pixel remembers the log intensity at its last
//! event and fires ON/OFF each time the log intensity has moved by its own contrast
//! threshold (mean [`SynthConfig::threshold`], per-pixel spread
//! [`SynthConfig::threshold_sigma`]); event times are interpolated linearly between
//! samples, to the microsecond; a refractory period suppresses events too close together;
//! leak (ON) and shot noise (either polarity) are Poisson processes per pixel.
//!
//! Only the pixels that the ball or the clutter can touch are re-rendered each step (the
//! background is static), so a second of a 1280x720 scene takes well under a second.
//! Everything is drawn from one ChaCha12 stream seeded by [`SynthConfig::seed`]; the same
//! configuration gives byte-identical output on one platform (float maths is not promised
//! bit-identical across platforms).

use std::io::{self, Write};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha12Rng;

use super::writer::Evt3Writer;
use super::{Event, Geometry};

/// Everything that shapes a synthetic recording.
#[derive(Debug, Clone)]
pub struct SynthConfig {
    /// RNG seed.
    pub seed: u64,
    /// Recording length.
    pub duration_us: u64,
    /// Flights, spread evenly over the recording.
    pub flights: u32,
    /// Mean launch speed (each flight varies it by up to 10 %).
    pub speed_m_s: f64,
    /// Lens focal length.
    pub focal_mm: f64,
    /// Camera-to-flight-plane distance.
    pub distance_m: f64,
    /// Ball diameter (40 mm table-tennis ball).
    pub ball_diameter_m: f64,
    /// Pixel pitch.
    pub pixel_um: f64,
    /// Sensor size.
    pub geometry: Geometry,
    /// Background clutter blobs.
    pub clutter: u32,
    /// Shot noise per pixel.
    pub shot_noise_hz: f64,
    /// Leak events per pixel.
    pub leak_hz: f64,
    /// Mean contrast threshold in log intensity.
    pub threshold: f64,
    /// Per-pixel spread (standard deviation) of the threshold.
    pub threshold_sigma: f64,
    /// Refractory period.
    pub refractory_us: u64,
    /// Simulation step for the ball (clutter moves every 10 steps).
    pub step_us: u64,
    /// Ball brightness (relative).
    pub ball_intensity: f64,
    /// Mean background brightness (relative).
    pub background: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            seed: 1,
            duration_us: 3_000_000,
            flights: 4,
            speed_m_s: 4.0,
            focal_mm: 8.0,
            distance_m: 3.0,
            ball_diameter_m: 0.040,
            pixel_um: 4.86,
            geometry: Geometry::EVK4,
            clutter: 0,
            shot_noise_hz: 0.1,
            leak_hz: 0.1,
            threshold: 0.25,
            threshold_sigma: 0.03,
            refractory_us: 500,
            step_us: 100,
            ball_intensity: 0.9,
            background: 0.45,
        }
    }
}

/// What was generated.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SynthStats {
    /// Events written.
    pub events: u64,
    /// Of which from intensity changes (ball, clutter).
    pub signal_events: u64,
    /// Of which leak and shot noise.
    pub noise_events: u64,
    /// Ground-truth rows written.
    pub gt_rows: u64,
}

const GRAVITY: f64 = 9.81;
const RESTITUTION: f64 = 0.85;
/// Clutter moves, and its pixels are re-rendered, once every this many steps.
const CLUTTER_EVERY: u64 = 10;
const EPS: f64 = 1e-3;

#[derive(Debug, Clone)]
struct Flight {
    t0: u64,
    t_end: u64,
    pos: [f64; 3],
    vel: [f64; 3],
    table_y: f64,
}

#[derive(Debug, Clone)]
struct Blob {
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
    r: f64,
    gain: f64,
}

struct Pixels {
    w: usize,
    h: usize,
    lref: Vec<f32>,
    lprev: Vec<f32>,
    tprev: Vec<u64>,
    last_ev: Vec<u64>,
    c_on: Vec<f32>,
    c_off: Vec<f32>,
    unsettled: Vec<usize>,
    unsettled_flag: Vec<bool>,
}

fn pixel_settled(px: &Pixels, idx: usize) -> bool {
    let d = px.lprev[idx] - px.lref[idx];
    d < px.c_on[idx] && d > -px.c_off[idx]
}

fn normal(rng: &mut ChaCha12Rng) -> f64 {
    // Box-Muller; one draw per call keeps the stream simple to reason about.
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn background(cfg: &SynthConfig, x: usize, y: usize) -> f64 {
    // A smooth, static texture: a moving ball then makes events on both its edges.
    let (xf, yf) = (x as f64, y as f64);
    cfg.background
        * (1.0 + 0.25 * (xf / 37.0).sin() * (yf / 23.0).cos() + 0.1 * (xf / 7.3 + yf / 11.1).sin())
}

/// The scene description shared by rendering and ground truth.
struct Scene {
    cfg: SynthConfig,
    f_px: f64,
    cx: f64,
    cy: f64,
    flights: Vec<Flight>,
    blobs: Vec<Blob>,
}

impl Scene {
    fn project(&self, p: &[f64; 3]) -> (f64, f64, f64) {
        let z = p[2].max(0.1);
        let u = self.cx + self.f_px * p[0] / z;
        let v = self.cy - self.f_px * p[1] / z;
        let r = self.f_px * self.cfg.ball_diameter_m / 2.0 / z;
        (u, v, r)
    }

    /// The ball disc (u, v, r) at time t, if a flight is on.
    fn ball(&self, t: u64) -> Option<(usize, f64, f64, f64)> {
        let (i, f) = self
            .flights
            .iter()
            .enumerate()
            .find(|(_, f)| t >= f.t0 && t < f.t_end)?;
        let (u, v, r) = self.project(&f.pos);
        Some((i, u, v, r))
    }

    fn intensity(&self, x: usize, y: usize, ball: Option<(f64, f64, f64)>) -> f64 {
        let mut i = background(&self.cfg, x, y);
        let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
        for b in &self.blobs {
            let d = ((px - b.x).powi(2) + (py - b.y).powi(2)).sqrt();
            let cov = (b.r + 0.5 - d).clamp(0.0, 1.0);
            i = i * (1.0 - cov) + i * b.gain * cov;
        }
        if let Some((u, v, r)) = ball {
            let d = ((px - u).powi(2) + (py - v).powi(2)).sqrt();
            let cov = (r + 0.5 - d).clamp(0.0, 1.0);
            i = i * (1.0 - cov) + self.cfg.ball_intensity * cov;
        }
        i
    }
}

fn plan(cfg: &SynthConfig, rng: &mut ChaCha12Rng, f_px: f64) -> (Vec<Flight>, Vec<Blob>) {
    let g = cfg.geometry;
    let half_w = cfg.distance_m * (g.width as f64 / 2.0) / f_px;
    let half_h = cfg.distance_m * (g.height as f64 / 2.0) / f_px;
    let n = cfg.flights.max(1) as u64;
    let slot = cfg.duration_us / n;
    let mut flights = Vec::new();
    for k in 0..cfg.flights as u64 {
        let from_left = k % 2 == 0;
        let dir = if from_left { 1.0 } else { -1.0 };
        let speed = cfg.speed_m_s * (0.9 + 0.2 * rng.random::<f64>());
        let elev = (5.0 + 20.0 * rng.random::<f64>()).to_radians();
        let vz = 0.3 * (2.0 * rng.random::<f64>() - 1.0);
        let y0 = -half_h * 0.5 + half_h * 0.6 * rng.random::<f64>();
        let start = k * slot + (slot as f64 * 0.1 * rng.random::<f64>()) as u64;
        flights.push(Flight {
            t0: start,
            t_end: (k * slot + slot * 9 / 10).min(cfg.duration_us),
            pos: [-dir * half_w * 1.05, y0, cfg.distance_m],
            vel: [dir * speed * elev.cos(), speed * elev.sin(), vz],
            table_y: -half_h * 0.8,
        });
    }
    let mut blobs = Vec::new();
    for _ in 0..cfg.clutter {
        let r = (g.width.min(g.height) as f64 * 0.03) * (1.0 + rng.random::<f64>());
        blobs.push(Blob {
            x: rng.random::<f64>() * g.width as f64,
            y: rng.random::<f64>() * g.height as f64,
            vx: 60.0 * (2.0 * rng.random::<f64>() - 1.0),
            vy: 30.0 * (2.0 * rng.random::<f64>() - 1.0),
            r,
            gain: 1.3 + 0.4 * rng.random::<f64>(),
        });
    }
    (flights, blobs)
}

fn step_flight(f: &mut Flight, dt_s: f64) {
    f.vel[1] -= GRAVITY * dt_s;
    for k in 0..3 {
        f.pos[k] += f.vel[k] * dt_s;
    }
    if f.pos[1] < f.table_y && f.vel[1] < 0.0 {
        f.pos[1] = 2.0 * f.table_y - f.pos[1];
        f.vel[1] *= -RESTITUTION;
    }
}

fn with(b: (usize, usize, usize, usize), i: u64) -> (usize, usize, usize, usize, u64) {
    (b.0, b.1, b.2, b.3, i)
}

/// Integer pixel box `[x0, x1) x [y0, y1)` around a disc, clipped to the sensor.
fn bbox(u: f64, v: f64, r: f64, w: usize, h: usize) -> (usize, usize, usize, usize) {
    let m = r + 2.0;
    let c = |a: f64, hi: usize| (a.max(0.0) as usize).min(hi);
    (
        c(u - m, w),
        c(u + m + 1.0, w),
        c(v - m, h),
        c(v + m + 1.0, h),
    )
}

#[allow(clippy::too_many_arguments)]
fn update_pixel(
    px: &mut Pixels,
    idx: usize,
    x: usize,
    y: usize,
    l1: f32,
    t1: u64,
    interval: u64,
    refractory: u64,
    out: &mut Vec<Event>,
) -> (u64, bool) {
    let l0 = px.lprev[idx];
    // Unvisited pixels kept their intensity until an object reached them, which happened
    // within this region's update interval.
    let t0 = px.tprev[idx].max(t1.saturating_sub(interval));
    let mut n = 0;
    let mut settled = true;
    for _ in 0..32 {
        let d = l1 - px.lref[idx];
        let (c, p) = if d >= px.c_on[idx] {
            (px.c_on[idx], 1u8)
        } else if d <= -px.c_off[idx] {
            (-px.c_off[idx], 0u8)
        } else {
            break;
        };
        let target = px.lref[idx] + c;
        let frac = if l1 != l0 {
            ((target - l0) / (l1 - l0)).clamp(0.0, 1.0) as f64
        } else {
            0.0
        };
        let mut te = t0 + ((t1 - t0) as f64 * frac) as u64;
        let last = px.last_ev[idx];
        if last != u64::MAX {
            // Refractory: the crossing fires as soon as the pixel is ready again, which
            // may be in a later step (the pixel then stays on the unsettled list).
            te = te.max(last.saturating_add(refractory));
        }
        if te > t1 {
            settled = false;
            break;
        }
        px.lref[idx] = target;
        px.last_ev[idx] = te;
        out.push(Event {
            t_us: te,
            x: x as u16,
            y: y as u16,
            p,
        });
        n += 1;
    }
    px.lprev[idx] = l1;
    px.tprev[idx] = t1;
    (n, settled)
}

/// Generates the recording: EVT 3.0 to `events`, ground truth CSV
/// (`t_us,x_px,y_px,radius_px,visible,flight`, every 1 ms) to `gt`.
pub fn generate<W1: Write, W2: Write>(
    cfg: &SynthConfig,
    events: W1,
    mut gt: W2,
) -> io::Result<SynthStats> {
    let mut rng = ChaCha12Rng::seed_from_u64(cfg.seed);
    let g = cfg.geometry;
    let (w, h) = (g.width as usize, g.height as usize);
    let f_px = cfg.focal_mm * 1e-3 / (cfg.pixel_um * 1e-6);
    let (flights, blobs) = plan(cfg, &mut rng, f_px);
    let mut scene = Scene {
        cfg: cfg.clone(),
        f_px,
        cx: w as f64 / 2.0,
        cy: h as f64 / 2.0,
        flights,
        blobs,
    };
    let n = w * h;
    let mut px = Pixels {
        w,
        h,
        lref: Vec::with_capacity(n),
        lprev: Vec::with_capacity(n),
        tprev: vec![0; n],
        last_ev: vec![u64::MAX; n],
        c_on: Vec::with_capacity(n),
        c_off: Vec::with_capacity(n),
        unsettled: Vec::new(),
        unsettled_flag: vec![false; n],
    };
    for y in 0..h {
        for x in 0..w {
            let l = (scene.intensity(x, y, None) + EPS).ln() as f32;
            px.lref.push(l);
            px.lprev.push(l);
        }
    }
    for _ in 0..n {
        let on = (cfg.threshold + cfg.threshold_sigma * normal(&mut rng)).max(0.05);
        let off = (cfg.threshold + cfg.threshold_sigma * normal(&mut rng)).max(0.05);
        px.c_on.push(on as f32);
        px.c_off.push(off as f32);
    }
    debug_assert_eq!((px.w, px.h), (w, h));

    let mut writer = Evt3Writer::new(events, g)?;
    writeln!(gt, "t_us,x_px,y_px,radius_px,visible,flight")?;
    let mut stats = SynthStats::default();
    let mut pending: Vec<Event> = Vec::new();
    let noise_rate = (cfg.shot_noise_hz + cfg.leak_hz).max(0.0) * n as f64;
    let leak_share = if noise_rate > 0.0 {
        cfg.leak_hz.max(0.0) * n as f64 / noise_rate
    } else {
        0.0
    };
    let exp = |rng: &mut ChaCha12Rng| -> f64 {
        let u: f64 = rng.random::<f64>().max(1e-300);
        -u.ln() / noise_rate * 1e6
    };
    let mut next_noise = if noise_rate > 0.0 {
        exp(&mut rng)
    } else {
        f64::INFINITY
    };
    let dt = cfg.step_us.max(1);
    let dt_s = dt as f64 * 1e-6;
    let mut prev_ball: Option<(f64, f64, f64)> = None;
    let mut t = 0u64;
    let mut step = 0u64;
    while t <= cfg.duration_us {
        // Ground truth at whole milliseconds, before moving on.
        if t.is_multiple_of(1000) {
            match scene.ball(t) {
                Some((i, u, v, r)) => {
                    let vis = u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64;
                    writeln!(gt, "{t},{u:.3},{v:.3},{r:.3},{},{i}", vis as u8)?;
                }
                None => writeln!(gt, "{t},0,0,0,0,-1")?,
            }
            stats.gt_rows += 1;
        }
        let t1 = t + dt;
        for f in scene.flights.iter_mut() {
            if t1 > f.t0 && t < f.t_end {
                step_flight(f, dt_s);
            }
        }
        let mut regions: Vec<(usize, usize, usize, usize, u64)> = Vec::with_capacity(4);
        let ball = scene.ball(t1).map(|(_, u, v, r)| (u, v, r));
        for b in [prev_ball, ball].into_iter().flatten() {
            regions.push(with(bbox(b.0, b.1, b.2, w, h), dt));
        }
        step += 1;
        if step.is_multiple_of(CLUTTER_EVERY) {
            let dtc = dt_s * CLUTTER_EVERY as f64;
            for b in scene.blobs.iter_mut() {
                regions.push(with(bbox(b.x, b.y, b.r, w, h), dt * CLUTTER_EVERY));
                b.x += b.vx * dtc;
                b.y += b.vy * dtc;
                if b.x < 0.0 || b.x > w as f64 {
                    b.vx = -b.vx;
                }
                if b.y < 0.0 || b.y > h as f64 {
                    b.vy = -b.vy;
                }
                regions.push(with(bbox(b.x, b.y, b.r, w, h), dt * CLUTTER_EVERY));
            }
        }
        prev_ball = ball;
        // Each pixel once per step even where boxes overlap: visit boxes in order and skip
        // pixels an earlier box already covered.
        for (k, &(x0, x1, y0, y1, interval)) in regions.iter().enumerate() {
            for y in y0..y1 {
                for x in x0..x1 {
                    let seen = regions[..k]
                        .iter()
                        .any(|&(a0, a1, b0, b1, _)| x >= a0 && x < a1 && y >= b0 && y < b1);
                    if seen {
                        continue;
                    }
                    let l1 = (scene.intensity(x, y, ball) + EPS).ln() as f32;
                    let idx = y * w + x;
                    let (k, settled) = update_pixel(
                        &mut px,
                        idx,
                        x,
                        y,
                        l1,
                        t1,
                        interval,
                        cfg.refractory_us,
                        &mut pending,
                    );
                    stats.signal_events += k;
                    if !settled && !px.unsettled_flag[idx] {
                        px.unsettled_flag[idx] = true;
                        px.unsettled.push(idx);
                    }
                }
            }
        }
        // Pixels held back by the refractory period fire once ready, even after the object
        // has left their box (else trailing edges would lose their OFF events).
        let waiting = std::mem::take(&mut px.unsettled);
        for idx in waiting {
            px.unsettled_flag[idx] = false;
            if px.tprev[idx] == t1 {
                // Already updated in a region this step.
                if !px.unsettled_flag[idx] && !pixel_settled(&px, idx) {
                    px.unsettled_flag[idx] = true;
                    px.unsettled.push(idx);
                }
                continue;
            }
            let l = px.lprev[idx];
            let (k, settled) = update_pixel(
                &mut px,
                idx,
                idx % w,
                idx / w,
                l,
                t1,
                dt,
                cfg.refractory_us,
                &mut pending,
            );
            stats.signal_events += k;
            if !settled {
                px.unsettled_flag[idx] = true;
                px.unsettled.push(idx);
            }
        }
        while next_noise < t1 as f64 {
            let te = next_noise as u64;
            let idx = rng.random_range(0..n);
            let p = if rng.random::<f64>() < leak_share {
                1
            } else {
                rng.random_range(0..2u8)
            };
            next_noise += exp(&mut rng);
            let last = px.last_ev[idx];
            if last != u64::MAX && te < last.saturating_add(cfg.refractory_us) {
                continue;
            }
            px.last_ev[idx] = te;
            pending.push(Event {
                t_us: te,
                x: (idx % w) as u16,
                y: (idx / w) as u16,
                p,
            });
            stats.noise_events += 1;
        }
        // Clutter interpolates back up to CLUTTER_EVERY steps: only older events are final.
        if step.is_multiple_of(CLUTTER_EVERY) || t1 > cfg.duration_us {
            let horizon = if t1 > cfg.duration_us {
                u64::MAX
            } else {
                t1.saturating_sub(dt * (CLUTTER_EVERY + 1))
            };
            pending.sort_unstable_by_key(|e| (e.t_us, e.y, e.x, e.p));
            let k = pending.partition_point(|e| e.t_us < horizon);
            for e in pending.drain(..k) {
                if e.t_us <= cfg.duration_us {
                    writer.push(&e)?;
                    stats.events += 1;
                }
            }
        }
        t = t1;
    }
    writer.finish()?;
    gt.flush()?;
    Ok(stats)
}
