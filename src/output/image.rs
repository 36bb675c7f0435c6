//! RGB8 images to draw results on (keypoints, correspondences, plans).

use std::path::Path;

use glam::Vec2;

use crate::io::{png, FileError};

/// An RGB8 image.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// Row-major RGB.
    pub rgb: Vec<u8>,
}

impl Image {
    /// A uniform image.
    pub fn filled(width: u32, height: u32, color: [u8; 3]) -> Self {
        Self { width, height, rgb: color.repeat(width as usize * height as usize) }
    }

    /// An image from RGB values in [0, 1] (`width × height × 3`), or grey when `rgb` does not
    /// hold that many values.
    pub fn from_unit_rgb(width: u32, height: u32, rgb: &[f32]) -> Self {
        if rgb.len() != width as usize * height as usize * 3 {
            return Self::filled(width, height, [128, 128, 128]);
        }
        Self { width, height, rgb: rgb.chunks_exact(3).flat_map(super::to_rgb8).collect() }
    }

    /// Sets a pixel if it is inside.
    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.width && (y as u32) < self.height {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// A straight line.
    pub fn line(&mut self, a: Vec2, b: Vec2, c: [u8; 3]) {
        if !(a.is_finite() && b.is_finite()) {
            return;
        }
        let n = (b - a).abs().max_element().ceil().clamp(1.0, 1e5) as usize;
        for s in 0..=n {
            let p = a + (b - a) * (s as f32 / n as f32);
            self.put(p.x.round() as i64, p.y.round() as i64, c);
        }
    }

    /// A filled disc.
    pub fn disc(&mut self, centre: Vec2, radius: f32, c: [u8; 3]) {
        if !(centre.is_finite() && radius.is_finite()) {
            return;
        }
        let r = radius.ceil().clamp(0.0, 1e4) as i64;
        for dy in -r..=r {
            for dx in -r..=r {
                if ((dx * dx + dy * dy) as f32) <= radius * radius {
                    self.put(centre.x.round() as i64 + dx, centre.y.round() as i64 + dy, c);
                }
            }
        }
    }

    /// A cross of half-size `r` (the planner's predicted keypoints).
    pub fn cross(&mut self, centre: Vec2, r: f32, c: [u8; 3]) {
        for d in [Vec2::new(r, r), Vec2::new(r, -r)] {
            self.line(centre - d, centre + d, c);
        }
    }

    /// Encodes the image as PNG and writes it (atomically).
    pub fn write_png(&self, path: &Path) -> Result<(), FileError> {
        png::write_rgb8(path, self.width, self.height, &self.rgb)
    }
}
