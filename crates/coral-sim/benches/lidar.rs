//! LiDAR scan cost in a town-sized scene.
//!
//! 500 m x 500 m grid town: streets every 50 m (10 m road, 2 m sidewalks),
//! six building boxes per block, poles and trees alternating every 12 m along
//! each sidewalk, bollards at two corners, a curb per block: 2,100 obstacles. The sensor drives
//! along a street, so each scan sees a realistic mix of building faces and
//! street furniture within 30 m.

use std::hint::black_box;

use coral_sim::geom::Vec2;
use coral_sim::lidar::{Lidar, LidarConfig};
use coral_sim::scene::{Obstacle, ObstacleClass, ObstacleShape, Scene};
use criterion::{criterion_group, criterion_main, Criterion};

const PITCH: f64 = 50.0;
const HALF_STREET: f64 = 7.0; // road 5 m + sidewalk 2 m either side of the centre line
const BLOCKS: usize = 10;

/// Tiny deterministic generator (splitmix64) so the layout is fixed.
struct Rng(u64);
impl Rng {
    fn f(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        lo + (hi - lo) * ((z >> 11) as f64 / (1u64 << 53) as f64)
    }
}

fn town() -> Scene {
    let mut rng = Rng(42);
    let mut obs = Vec::new();
    let bx = |c: [f64; 2], hl: f64, hw: f64, yaw: f64, h: f64, class| Obstacle {
        shape: ObstacleShape::Box { center: c, half_length_m: hl, half_width_m: hw, yaw_rad: yaw },
        height_m: h,
        class,
    };
    let disc = |c: [f64; 2], r: f64, h: f64, class| Obstacle {
        shape: ObstacleShape::Circle { center: c, radius_m: r },
        height_m: h,
        class,
    };
    for bi in 0..BLOCKS {
        for bj in 0..BLOCKS {
            let (x0, y0) = (bi as f64 * PITCH + HALF_STREET, bj as f64 * PITCH + HALF_STREET);
            let side = PITCH - 2.0 * HALF_STREET; // 36 m
            // 3 x 2 lots of 12 m x 18 m, each with a building set back 0.5-2 m.
            for li in 0..3 {
                for lj in 0..2 {
                    let (lx, ly) = (x0 + li as f64 * 12.0, y0 + lj as f64 * 18.0);
                    let (hl, hw) = (rng.f(4.0, 5.5), rng.f(6.0, 8.5));
                    let c = [lx + 6.0 + rng.f(-0.5, 0.5), ly + 9.0 + rng.f(-0.5, 0.5)];
                    obs.push(bx(c, hl, hw, rng.f(-0.03, 0.03), rng.f(6.0, 40.0), ObstacleClass::Building));
                }
            }
            // Street furniture on the sidewalk ring 1 m outside the block.
            let ring = 1.0;
            let mut k = 0;
            let mut s = 3.0;
            while s < side {
                for (px, py) in [
                    (x0 + s, y0 - ring),
                    (x0 + s, y0 + side + ring),
                    (x0 - ring, y0 + s),
                    (x0 + side + ring, y0 + s),
                ] {
                    obs.push(if k % 2 == 0 {
                        disc([px, py], 0.15, 6.0, ObstacleClass::Pole)
                    } else {
                        disc([px, py], rng.f(0.3, 0.6), 8.0, ObstacleClass::Tree)
                    });
                }
                k += 1;
                s += 12.0;
            }
            for (px, py) in [(x0 - ring, y0 - ring), (x0 + side + ring, y0 + side + ring)] {
                obs.push(disc([px, py], 0.1, 1.0, ObstacleClass::Bollard));
            }
            // Curbs (too low for the LiDAR, still BVH candidates).
            obs.push(bx([x0 + side / 2.0, y0 - 2.0], side / 2.0, 0.1, 0.0, 0.15, ObstacleClass::Curb));
        }
    }
    Scene::new(obs).expect("bench town is valid")
}

fn bench_lidar(c: &mut Criterion) {
    let scene = town();
    eprintln!("town scene: {} obstacles", scene.len());
    let mut lidar = Lidar::new(LidarConfig::default()).unwrap();
    let mut out = vec![0.0f32; 64];
    // Poses along the eastbound lane of the street y = 250, with a little
    // heading noise, cycling so caches see varied neighbourhoods.
    let mut rng = Rng(7);
    let poses: Vec<(Vec2, f64)> =
        (0..256).map(|k| (Vec2::new(60.0 + k as f64 * 1.5, 250.0 - 2.5), rng.f(-0.2, 0.2))).collect();
    let mut i = 0;
    c.bench_function("lidar_scan_64_town_street", |b| {
        b.iter(|| {
            let (p, yaw) = poses[i % poses.len()];
            i += 1;
            lidar.scan(black_box(&scene), black_box(p), black_box(yaw), &mut out).unwrap();
            black_box(&out);
        })
    });
    // Random poses on any street, any heading.
    let poses: Vec<(Vec2, f64)> = (0..256)
        .map(|_| {
            let along = rng.f(10.0, 490.0);
            let street = (rng.f(1.0, 9.0) as usize) as f64 * PITCH + rng.f(-4.0, 4.0);
            let yaw = rng.f(-std::f64::consts::PI, std::f64::consts::PI);
            (if rng.f(0.0, 1.0) < 0.5 { Vec2::new(along, street) } else { Vec2::new(street, along) }, yaw)
        })
        .collect();
    let mut i = 0;
    c.bench_function("lidar_scan_64_town_random", |b| {
        b.iter(|| {
            let (p, yaw) = poses[i % poses.len()];
            i += 1;
            lidar.scan(black_box(&scene), black_box(p), black_box(yaw), &mut out).unwrap();
            black_box(&out);
        })
    });
}

criterion_group!(benches, bench_lidar);
criterion_main!(benches);
