//! Learning-curve and path plots as PNG files: a small raster plotter (axes, grid, tick labels
//! in a built-in 5x7 font, polylines, circles) over an RGB buffer, encoded with `png`.

use std::path::Path;

use anyhow::{Context, Result};

/// An RGB colour.
pub type Rgb = [u8; 3];
/// Series colours.
pub const COLOURS: [Rgb; 4] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [148, 103, 189],
];
const GREY: Rgb = [200, 200, 200];
const BLACK: Rgb = [0, 0, 0];

/// An RGB image.
pub struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

/// 5x7 glyphs, one byte per row (low 5 bits, MSB left).
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        '/' => [1, 1, 2, 4, 8, 16, 16],
        ',' => [0, 0, 0, 0, 12, 4, 8],
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [28, 18, 17, 17, 17, 18, 28],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 10, 4, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        _ => [0; 7],
    }
}

impl Canvas {
    /// A white canvas.
    pub fn new(w: usize, h: usize) -> Self {
        Self {
            w,
            h,
            px: vec![255; w * h * 3],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = (y as usize * self.w + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    /// A line of width `thick` pixels.
    pub fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: Rgb, thick: i64) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for s in 0..=n {
            let t = s as f64 / n as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            for dx in 0..thick {
                for dy in 0..thick {
                    self.set(x as i64 + dx - thick / 2, y as i64 + dy - thick / 2, c);
                }
            }
        }
    }

    /// A circle outline.
    pub fn circle(&mut self, (cx, cy): (f64, f64), r: f64, c: Rgb) {
        let n = ((r * 8.0) as usize).max(16);
        let mut prev = (cx + r, cy);
        for s in 1..=n {
            let a = std::f64::consts::TAU * s as f64 / n as f64;
            let p = (cx + r * a.cos(), cy + r * a.sin());
            self.line(prev, p, c, 1);
            prev = p;
        }
    }

    /// Text at `(x, y)` (top left), `scale` pixels per font pixel.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: Rgb, scale: i64) {
        for (i, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (16 >> col) != 0 {
                        for dx in 0..scale {
                            for dy in 0..scale {
                                self.set(
                                    x + (i as i64 * 6 + col) * scale + dx,
                                    y + row as i64 * scale + dy,
                                    c,
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// Writes the image as a PNG file.
    pub fn save(&self, path: &Path) -> Result<()> {
        let tmp = path.with_extension("png.tmp");
        let file =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let mut enc =
            png::Encoder::new(std::io::BufWriter::new(file), self.w as u32, self.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().context("writing the PNG header")?;
        writer
            .write_image_data(&self.px)
            .context("writing the PNG data")?;
        writer.finish().context("finishing the PNG")?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }
}

/// Round tick steps covering `[lo, hi]` with about `n` ticks.
fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / n as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + step * 1e-9 {
        out.push(t);
        t += step;
    }
    out
}

fn label(v: f64) -> String {
    let v = if v.abs() < 1e-9 { 0.0 } else { v };
    if v.abs() >= 1000.0 || v == v.round() {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

/// A frame mapping data coordinates to pixels.
pub struct Axes {
    /// Left, top, right, bottom of the plot area, pixels.
    pub area: (f64, f64, f64, f64),
    /// x range.
    pub x: (f64, f64),
    /// y range.
    pub y: (f64, f64),
}

impl Axes {
    /// Pixel position of a data point.
    pub fn at(&self, x: f64, y: f64) -> (f64, f64) {
        let (l, t, r, b) = self.area;
        (
            l + (x - self.x.0) / (self.x.1 - self.x.0).max(1e-12) * (r - l),
            b - (y - self.y.0) / (self.y.1 - self.y.0).max(1e-12) * (b - t),
        )
    }

    /// Frame, grid, tick labels, title and axis names.
    pub fn draw(&self, c: &mut Canvas, title: &str, xname: &str, yname: &str) {
        let (l, t, r, b) = self.area;
        for x in ticks(self.x.0, self.x.1, 6) {
            let (px, _) = self.at(x, self.y.0);
            c.line((px, t), (px, b), GREY, 1);
            let s = label(x);
            c.text(
                px as i64 - (s.len() as i64 * 6) / 2,
                b as i64 + 6,
                &s,
                BLACK,
                1,
            );
        }
        for y in ticks(self.y.0, self.y.1, 5) {
            let (_, py) = self.at(self.x.0, y);
            c.line((l, py), (r, py), GREY, 1);
            let s = label(y);
            c.text(
                l as i64 - 6 - s.len() as i64 * 6,
                py as i64 - 3,
                &s,
                BLACK,
                1,
            );
        }
        for (a, z) in [
            ((l, t), (r, t)),
            ((r, t), (r, b)),
            ((r, b), (l, b)),
            ((l, b), (l, t)),
        ] {
            c.line(a, z, BLACK, 1);
        }
        c.text(l as i64, t as i64 - 24, title, BLACK, 2);
        c.text(
            ((l + r) / 2.0) as i64 - (xname.len() as i64 * 6) / 2,
            b as i64 + 20,
            xname,
            BLACK,
            1,
        );
        c.text((l as i64 - 64).max(0), t as i64 - 12, yname, BLACK, 1);
    }
}

/// A line chart of named series `(x, y)` on common axes, saved to `path`.
pub fn line_chart(
    path: &Path,
    title: &str,
    xname: &str,
    yname: &str,
    series: &[(&str, &[(f64, f64)])],
    y_range: Option<(f64, f64)>,
) -> Result<()> {
    let (w, h) = (800usize, 480usize);
    let mut c = Canvas::new(w, h);
    let points = series.iter().flat_map(|(_, s)| s.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in points.filter(|(x, y)| x.is_finite() && y.is_finite()) {
        x0 = x0.min(*x);
        x1 = x1.max(*x);
        y0 = y0.min(*y);
        y1 = y1.max(*y);
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 < 1e-9 {
        x1 = x0 + 1.0;
    }
    if let Some(r) = y_range {
        (y0, y1) = r;
    } else {
        let pad = ((y1 - y0) * 0.05).max(1e-3);
        (y0, y1) = (y0 - pad, y1 + pad);
    }
    let axes = Axes {
        area: (70.0, 50.0, w as f64 - 20.0, h as f64 - 50.0),
        x: (x0, x1),
        y: (y0, y1),
    };
    axes.draw(&mut c, title, xname, yname);
    for (i, (name, s)) in series.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let mut prev: Option<(f64, f64)> = None;
        for (x, y) in s.iter().filter(|(x, y)| x.is_finite() && y.is_finite()) {
            let p = axes.at(*x, y.clamp(y0, y1));
            if let Some(q) = prev {
                c.line(q, p, colour, 2);
            }
            prev = Some(p);
        }
        let ly = 60 + 14 * i as i64;
        c.line(
            (w as f64 - 190.0, ly as f64 + 3.0),
            (w as f64 - 170.0, ly as f64 + 3.0),
            colour,
            3,
        );
        c.text(w as i64 - 164, ly, name, BLACK, 1);
    }
    c.save(path)
}

/// One point of a band: `(x, mean, low, high)`.
pub type BandPoint = (f64, f64, f64, f64);

/// Series of `(x, mean, low, high)` on common axes: each mean as a line over its band
/// `[low, high]`, shaded in a light tint of the line's colour, saved to `path`.
pub fn band_chart(
    path: &Path,
    title: &str,
    xname: &str,
    yname: &str,
    series: &[(&str, &[BandPoint])],
    y_range: Option<(f64, f64)>,
) -> Result<()> {
    let (w, h) = (800usize, 480usize);
    let mut c = Canvas::new(w, h);
    let finite = |p: &&BandPoint| p.0.is_finite() && p.2.is_finite() && p.3.is_finite();
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in series.iter().flat_map(|(_, s)| s.iter()).filter(finite) {
        x0 = x0.min(p.0);
        x1 = x1.max(p.0);
        y0 = y0.min(p.2);
        y1 = y1.max(p.3);
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 < 1e-9 {
        x1 = x0 + 1.0;
    }
    if let Some(r) = y_range {
        (y0, y1) = r;
    } else {
        let pad = ((y1 - y0) * 0.05).max(1e-3);
        (y0, y1) = (y0 - pad, y1 + pad);
    }
    let axes = Axes {
        area: (70.0, 50.0, w as f64 - 20.0, h as f64 - 50.0),
        x: (x0, x1),
        y: (y0, y1),
    };
    axes.draw(&mut c, title, xname, yname);
    for (i, (_, s)) in series.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let tint = colour.map(|v| (v as u16 + 3 * 255).div_euclid(4) as u8);
        for p in s.iter().filter(finite) {
            let lo = axes.at(p.0, p.2.clamp(y0, y1));
            let hi = axes.at(p.0, p.3.clamp(y0, y1));
            c.line(lo, hi, tint, 2);
        }
    }
    for (i, (name, s)) in series.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let mut prev: Option<(f64, f64)> = None;
        for p in s.iter().filter(finite) {
            let q = axes.at(p.0, p.1.clamp(y0, y1));
            if let Some(r) = prev {
                c.line(r, q, colour, 2);
            }
            prev = Some(q);
        }
        let ly = 60 + 14 * i as i64;
        c.line(
            (w as f64 - 190.0, ly as f64 + 3.0),
            (w as f64 - 170.0, ly as f64 + 3.0),
            colour,
            3,
        );
        c.text(w as i64 - 164, ly, name, BLACK, 1);
    }
    c.save(path)
}

/// The mean over a trailing window of `n` values at each point.
pub fn moving_average(v: &[f64], n: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(v.len());
    let mut sum = 0.0;
    for i in 0..v.len() {
        sum += v[i];
        if i >= n {
            sum -= v[i - n];
        }
        out.push(sum / (i + 1).min(n) as f64);
    }
    out
}
