//! 8-bit grey images, the one pixel format everything after capture works on. Pure: reading
//! and writing image files is `crate::store::image_file`.

use super::VisionError;

/// Largest image accepted, in pixels (64 Mpx: a 20000x20000 file would need 400 MB+ to decode,
/// too much for the appliance).
pub const MAX_IMAGE_PIXELS: u64 = 64 * 1024 * 1024;

/// An 8-bit single-channel image, row-major without padding.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl GreyImage {
    /// An image from its pixels (`data.len()` must be `width * height`).
    pub fn new(width: u32, height: u32, data: Vec<u8>) -> Result<Self, VisionError> {
        if width == 0 || height == 0 || data.len() as u64 != width as u64 * height as u64 {
            return Err(VisionError::BadImage(format!(
                "{width}x{height} px image with {} bytes of pixels",
                data.len()
            )));
        }
        Ok(GreyImage {
            width,
            height,
            data,
        })
    }

    /// A uniform image.
    pub fn filled(width: u32, height: u32, value: u8) -> Self {
        GreyImage {
            width,
            height,
            data: vec![value; width as usize * height as usize],
        }
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    pub fn data(&self) -> &[u8] {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    /// Makes this image `width` x `height` px, reusing its buffer when it is large enough (a
    /// frame source fills the same image on every frame). The pixels are left as they were.
    pub fn resize_for(&mut self, width: u32, height: u32) {
        self.width = width;
        self.height = height;
        self.data.resize(width as usize * height as usize, 0);
    }

    /// This image reduced `factor` times in each direction into `out` (its buffer reused): each
    /// pixel the mean of a `factor` x `factor` block, rounded; a partial block at the right or
    /// bottom edge is left out. Pixel (u, v) of `out` is centred on (factor u + (factor - 1) / 2,
    /// factor v + (factor - 1) / 2) here. `factor` 0 or 1 copies.
    pub fn decimate_into(&self, factor: u32, out: &mut GreyImage) {
        let f = (factor.max(1) as usize)
            .min(self.width as usize)
            .min(self.height as usize);
        let (w, h) = (self.width as usize / f, self.height as usize / f);
        out.resize_for(w as u32, h as u32);
        let stride = self.width as usize;
        let (area, half) = ((f * f) as u32, (f * f / 2) as u32);
        // Block by block (no buffer: a frame loop may call this); the block's f rows stay in
        // cache while a row of `out` is made.
        for v in 0..h {
            let rows = &self.data[v * f * stride..];
            for (u, o) in out.data[v * w..(v + 1) * w].iter_mut().enumerate() {
                let mut sum = 0u32;
                for r in 0..f {
                    let start = r * stride + u * f;
                    sum += rows[start..start + f]
                        .iter()
                        .map(|&p| p as u32)
                        .sum::<u32>();
                }
                *o = ((sum + half) / area) as u8;
            }
        }
    }

    /// The pixel at column x, row y.
    pub fn get(&self, x: u32, y: u32) -> u8 {
        self.data[y as usize * self.width as usize + x as usize]
    }

    /// Bilinear intensity at (x, y) px (pixel-centre convention); `None` outside the image or
    /// for a coordinate that is not a number.
    #[inline]
    pub fn bilinear(&self, x: f64, y: f64) -> Option<f64> {
        let (w, h) = (self.width as i64, self.height as i64);
        if !(x.is_finite() && y.is_finite()) {
            return None;
        }
        let (x0, y0) = (x.floor(), y.floor());
        let (ix, iy) = (x0 as i64, y0 as i64);
        if ix < 0 || iy < 0 || ix + 1 >= w || iy + 1 >= h {
            return None;
        }
        let (fx, fy) = (x - x0, y - y0);
        let d = &self.data;
        let i = (iy * w + ix) as usize;
        let w = w as usize;
        let (a, b, c, e) = (
            d[i] as f64,
            d[i + 1] as f64,
            d[i + w] as f64,
            d[i + w + 1] as f64,
        );
        Some((a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + e * fx) * fy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_decimated_image_holds_the_rounded_means_of_its_blocks() {
        // 9 x 5 px, pixel (x, y) = 10 x + y: 2x gives 4 x 2 blocks (the last column and row
        // are left out), each the mean of its four.
        let data: Vec<u8> = (0..5)
            .flat_map(|y| (0..9).map(move |x| 10 * x + y))
            .collect();
        let image = GreyImage::new(9, 5, data).unwrap();
        let mut out = GreyImage::filled(1, 1, 0);
        image.decimate_into(2, &mut out);
        assert_eq!((out.width(), out.height()), (4, 2));
        for v in 0..2u32 {
            for u in 0..4u32 {
                let mean = (10.0 * (2 * u) as f64 + 5.0) + (2 * v) as f64 + 0.5;
                assert_eq!(out.get(u, v), mean.round() as u8, "({u}, {v})");
            }
        }
        // Factors beyond the image's size reduce as far as it goes; 0 and 1 copy.
        image.decimate_into(8, &mut out);
        assert_eq!((out.width(), out.height()), (1, 1));
        image.decimate_into(0, &mut out);
        assert_eq!(out, image);
    }
}
