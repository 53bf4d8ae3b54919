//! Single-threaded rendering throughput of both domains at 160x96 and 640x360.
//!
//! Prints wall-clock frames/s and frames per CPU-second of this process (from
//! /proc/self/stat), which is the per-core figure when other jobs share the machine.

use std::time::Instant;

use mvsa_sim::{World, WorldParams};

/// User + system CPU seconds of this process, if /proc is available.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

fn main() {
    for domain in ["onion_sorting", "patrol"] {
        for (w, h) in [(160u32, 96u32), (640, 360)] {
            let params = WorldParams {
                width: w,
                height: h,
                ..WorldParams::default()
            };
            let world = match World::from_name(domain, 1, params) {
                Ok(w) => w,
                Err(e) => {
                    eprintln!("{e}");
                    return;
                }
            };
            let mut frame = world.new_frame();
            let cams = world.cameras().len();
            let n = if w > 200 { 150 } else { 1500 };
            for i in 0..10 {
                let _ = world.render(i % cams, i as i64 * 100_000_000, &mut frame);
            }
            let cpu0 = cpu_seconds();
            let start = Instant::now();
            for i in 0..n {
                let _ = world.render(i % cams, i as i64 * 100_000_000, &mut frame);
            }
            let wall = start.elapsed().as_secs_f64();
            let cpu = cpu_seconds()
                .zip(cpu0)
                .map(|(b, a)| b - a)
                .filter(|c| *c > 0.0);
            let per_cpu = cpu.map_or("-".to_string(), |c| format!("{:.1}", n as f64 / c));
            println!(
                "{domain:<14} {w}x{h}: {:7.1} frames/s wall, {per_cpu:>7} frames per CPU-second ({n} frames, cameras in turn)",
                n as f64 / wall
            );
        }
    }
}
