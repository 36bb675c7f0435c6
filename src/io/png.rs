//! PNG images: decoding with the pixel type checked (8-bit RGB or RGBA colour, 16-bit
//! grayscale depth, 8-bit grayscale labels) and encoding 8-bit RGB and grayscale.

use std::path::Path;

use super::{write_atomic, FileError};

/// An 8-bit image as decoded: `channels` values per pixel, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pixels<T> {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// The values, `width × height × channels`.
    pub data: Vec<T>,
}

fn open(path: &Path) -> Result<image::DynamicImage, FileError> {
    let reader = image::ImageReader::open(path).map_err(|e| FileError::io(path, e))?;
    reader.decode().map_err(|e| FileError::format(path, format!("cannot decode image: {e}")))
}

/// The size of an image file (width, height), read from its header only.
pub fn dimensions(path: &Path) -> Result<(u32, u32), FileError> {
    image::image_dimensions(path).map_err(|e| match e {
        image::ImageError::IoError(e) => FileError::io(path, e),
        e => FileError::format(path, e.to_string()),
    })
}

/// An 8-bit RGB or RGBA image as RGB bytes (alpha dropped); `what` names it in the error for
/// any other pixel type.
pub fn read_rgb8(path: &Path, what: &str) -> Result<Pixels<u8>, FileError> {
    let img = open(path)?;
    // Grayscale of up to 16 bits is read as grey RGB; alpha only as 8-bit RGBA.
    let alpha_ok = !img.color().has_alpha() || matches!(img, image::DynamicImage::ImageRgba8(_));
    if !alpha_ok || img.color().bits_per_pixel() > 32 {
        return Err(wrong_type(path, what, "an 8-bit RGB or RGBA", &img));
    }
    Ok(pixels(img.to_rgb8()))
}

/// A 16-bit grayscale image; `what` names it in the error for any other pixel type.
pub fn read_gray16(path: &Path, what: &str) -> Result<Pixels<u16>, FileError> {
    match open(path)? {
        image::DynamicImage::ImageLuma16(img) => Ok(pixels(img)),
        other => Err(wrong_type(path, what, "a 16-bit grayscale", &other)),
    }
}

/// An 8-bit grayscale image; `what` names it in the error for any other pixel type.
pub fn read_gray8(path: &Path, what: &str) -> Result<Pixels<u8>, FileError> {
    match open(path)? {
        image::DynamicImage::ImageLuma8(img) => Ok(pixels(img)),
        other => Err(wrong_type(path, what, "an 8-bit grayscale", &other)),
    }
}

fn pixels<P: image::Pixel>(img: image::ImageBuffer<P, Vec<P::Subpixel>>) -> Pixels<P::Subpixel> {
    let (width, height) = img.dimensions();
    Pixels { width, height, data: img.into_raw() }
}

fn wrong_type(path: &Path, what: &str, expected: &str, found: &image::DynamicImage) -> FileError {
    FileError::format(path, format!("{what} must be {expected} PNG, found {:?}", found.color()))
}

/// Writes 8-bit RGB pixels (`width × height × 3` bytes) as PNG, atomically.
pub fn write_rgb8(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), FileError> {
    write(path, width, height, rgb, image::ExtendedColorType::Rgb8)
}

/// Writes 8-bit grayscale pixels (labels, `width × height` bytes) as PNG, atomically.
pub fn write_gray8(path: &Path, width: u32, height: u32, values: &[u8]) -> Result<(), FileError> {
    write(path, width, height, values, image::ExtendedColorType::L8)
}

fn write(path: &Path, width: u32, height: u32, data: &[u8], kind: image::ExtendedColorType) -> Result<(), FileError> {
    // The encoder panics on a buffer of another length; this is the caller's error.
    let needed = width as u64 * height as u64 * kind.channel_count() as u64;
    if data.len() as u64 != needed {
        return Err(FileError::format(
            path,
            format!("{} bytes for a {width}×{height} image of {:?}, which needs {needed}", data.len(), kind),
        ));
    }
    let mut bytes = Vec::new();
    image::ImageEncoder::write_image(image::codecs::png::PngEncoder::new(&mut bytes), data, width, height, kind)
        .map_err(|e| FileError::format(path, format!("cannot encode PNG: {e}")))?;
    write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_pixel_types_checked() {
        let dir = std::env::temp_dir().join(format!("d3f-png-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (rgb, gray) = (dir.join("rgb.png"), dir.join("gray.png"));
        let data: Vec<u8> = (0..2 * 3 * 3).map(|i| i as u8 * 7).collect();
        write_rgb8(&rgb, 2, 3, &data).unwrap();
        write_gray8(&gray, 3, 2, &[1, 2, 3, 4, 5, 6]).unwrap();
        assert_eq!(read_rgb8(&rgb, "colour").unwrap(), Pixels { width: 2, height: 3, data });
        assert_eq!(read_gray8(&gray, "mask").unwrap().data, vec![1, 2, 3, 4, 5, 6]);
        assert_eq!(dimensions(&gray).unwrap(), (3, 2));
        let e = read_gray16(&gray, "depth").unwrap_err().to_string();
        assert!(e.contains("gray.png") && e.contains("depth must be a 16-bit grayscale PNG"), "{e}");
        assert!(matches!(read_gray8(&dir.join("none.png"), "mask"), Err(FileError::Io { .. })));
        assert!(write_rgb8(&rgb, 5, 5, &[0; 3]).is_err(), "too few bytes for the size");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
