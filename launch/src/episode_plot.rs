//! The picture of one evaluated episode: top (x-y) and side (x-z) views of the end-effector
//! path, the target path and the obstacles.

use std::path::Path;

use alsac_actor::sim::env::PandaEnv;
use anyhow::Result;

use crate::plot::{Axes, Canvas, COLOURS};

/// Positions of one episode, for the plot.
pub struct Trace {
    ee: Vec<[f32; 3]>,
    target: Vec<[f32; 3]>,
    obstacles: Vec<[[f32; 3]; 3]>,
    radii: [f32; 3],
}

impl Trace {
    /// An empty trace of the episode `env` just started.
    pub fn new(env: &PandaEnv) -> Self {
        let (_, o) = env.scene();
        Self {
            ee: Vec::new(),
            target: Vec::new(),
            obstacles: Vec::new(),
            radii: [o[0].radius, o[1].radius, o[2].radius],
        }
    }

    /// World positions now (whatever frame the observation uses).
    pub fn record(&mut self, env: &PandaEnv) {
        let (target, obstacles) = env.scene();
        self.ee.push(env.arm().tcp_pose().translation.to_array());
        self.target.push(target.to_array());
        self.obstacles
            .push(std::array::from_fn(|i| obstacles[i].position.to_array()));
    }
}

/// Top (x-y) and side (x-z) views side by side, equal scales.
pub fn draw_episode(path: &Path, t: &Trace) -> Result<()> {
    let (w, h) = (1000usize, 520usize);
    let mut c = Canvas::new(w, h);
    for (panel, (j, name)) in [(1usize, "TOP VIEW (X-Y)"), (2usize, "SIDE VIEW (X-Z)")]
        .iter()
        .enumerate()
    {
        let pts =
            t.ee.iter()
                .chain(&t.target)
                .chain(t.obstacles.iter().flatten());
        let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
        for p in pts {
            for (d, v) in [p[0], p[*j]].iter().enumerate() {
                lo[d] = lo[d].min(*v - 0.3);
                hi[d] = hi[d].max(*v + 0.3);
            }
        }
        // Equal scales: the larger span for both axes.
        let span = (hi[0] - lo[0]).max(hi[1] - lo[1]) as f64;
        let (cx, cy) = (
            f64::from(lo[0] + hi[0]) / 2.0,
            f64::from(lo[1] + hi[1]) / 2.0,
        );
        let left = 70.0 + panel as f64 * 490.0;
        let axes = Axes {
            area: (left, 50.0, left + 400.0, 450.0),
            x: (cx - span / 2.0, cx + span / 2.0),
            y: (cy - span / 2.0, cy + span / 2.0),
        };
        let yname = if *j == 1 { "Y (M)" } else { "Z (M)" };
        axes.draw(&mut c, name, "X (M)", yname);
        let px_per_m = 400.0 / span;
        for (i, radius) in t.radii.iter().enumerate() {
            for (s, o) in t.obstacles.iter().enumerate() {
                if s % 10 == 0 || s + 1 == t.obstacles.len() {
                    let p = axes.at(f64::from(o[i][0]), f64::from(o[i][*j]));
                    c.circle(p, f64::from(*radius) * px_per_m, [170, 170, 170]);
                }
            }
        }
        // The target's sphere (radius 5 cm) where the episode starts: in the side view its path
        // along y is a single point.
        if let Some(p) = t.target.first() {
            let c0 = axes.at(f64::from(p[0]), f64::from(p[*j]));
            c.circle(c0, 0.05 * px_per_m, COLOURS[1]);
        }
        for (series, colour) in [(&t.target, COLOURS[1]), (&t.ee, COLOURS[0])] {
            for pair in series.windows(2) {
                let a = axes.at(f64::from(pair[0][0]), f64::from(pair[0][*j]));
                let b = axes.at(f64::from(pair[1][0]), f64::from(pair[1][*j]));
                c.line(a, b, colour, 2);
            }
        }
    }
    c.line((380.0, 490.0), (400.0, 490.0), COLOURS[0], 3);
    c.text(406, 487, "END EFFECTOR", [0, 0, 0], 1);
    c.line((500.0, 490.0), (520.0, 490.0), COLOURS[1], 3);
    c.text(526, 487, "TARGET", [0, 0, 0], 1);
    c.circle((610.0, 490.0), 6.0, [170, 170, 170]);
    c.text(622, 487, "OBSTACLES", [0, 0, 0], 1);
    c.save(path)
}
