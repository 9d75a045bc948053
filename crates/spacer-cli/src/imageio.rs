//! Reading the operator's inputs strictly, the same way for the command line and the server:
//! files with a size limit, and PNG and JPEG images that are refused when damaged (truncated,
//! or with a header that promises more than the data holds) instead of being padded with grey.

use std::io::Read;
use std::path::Path;

use image::RgbImage;
use spacer_prefs::PreferenceContext;

use crate::engine::{check_dimensions, MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE};
use crate::{Error, Result};

/// Largest image file read from disk (`--image`, `open` in the server), in bytes (64 MiB).
pub(crate) const MAX_IMAGE_FILE_BYTES: u64 = 64 * 1024 * 1024;
/// Largest preference context file read from disk (`--prefs`), in bytes (1 MiB).
pub(crate) const MAX_PREFS_FILE_BYTES: u64 = 1024 * 1024;

/// Reads a whole file of at most `limit` bytes; a larger one (or an endless one such as
/// `/dev/zero`) is an error that says so, read no further than the limit.
pub(crate) fn read_file_limited(path: &Path, limit: u64, what: &str) -> Result<Vec<u8>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io("open", path, e))?;
    let mut bytes = Vec::new();
    file.take(limit.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| Error::io("read", path, e))?;
    if bytes.len() as u64 > limit {
        return Err(Error::invalid(
            what,
            format!(
                "{} is larger than the {} byte limit for {what}; give a smaller file",
                path.display(),
                limit
            ),
        ));
    }
    Ok(bytes)
}

/// Reads and validates a preference context file (at most 1 MiB) for an image of `image_size`
/// pixels.
pub fn load_context(path: &Path, image_size: Option<(u32, u32)>) -> Result<PreferenceContext> {
    let bytes = read_file_limited(path, MAX_PREFS_FILE_BYTES, "the preference context")?;
    let text = std::str::from_utf8(&bytes).map_err(|_| {
        Error::invalid(
            "the preference context",
            format!("{} is not UTF-8 text; give a JSON file", path.display()),
        )
    })?;
    Ok(PreferenceContext::from_json_str(text, image_size)?)
}

/// Reads and decodes an image file of at most 64 MiB (see [`decode_image`]).
pub fn load_image(path: &Path) -> Result<RgbImage> {
    let bytes = read_file_limited(path, MAX_IMAGE_FILE_BYTES, "the image")?;
    decode_image(&bytes, &path.display().to_string())
}

/// Decodes an image from bytes (PNG or JPEG), checking its dimensions from the header before
/// decoding the pixels, so that a tiny file claiming a huge image is refused cheaply. Damaged
/// files are errors: a PNG must decode completely, and a JPEG must hold the compressed data
/// its header promises up to its end-of-image marker ([`check_jpeg_structure`]) and decode
/// without running out of data.
pub fn decode_image(bytes: &[u8], what: &str) -> Result<RgbImage> {
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::io("read", what, e))?;
    let format = match reader.format() {
        Some(f @ (image::ImageFormat::Png | image::ImageFormat::Jpeg)) => f,
        _ => {
            return Err(Error::invalid(
                what,
                "is not an image this tool reads; give a PNG or JPEG file",
            ))
        }
    };
    let (width, height) = reader.into_dimensions().map_err(|source| Error::Image {
        what: format!("{what} does not decode as an image (PNG or JPEG)"),
        source,
    })?;
    check_dimensions(width, height)?;
    match format {
        image::ImageFormat::Jpeg => decode_jpeg(bytes, what),
        _ => decode_png(bytes, what),
    }
}

fn decode_png(bytes: &[u8], what: &str) -> Result<RgbImage> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes));
    reader.set_format(image::ImageFormat::Png);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_IMAGE_PIXELS * 8);
    reader.limits(limits);
    let image = reader.decode().map_err(|source| Error::Image {
        what: format!("{what} does not decode as an image (PNG or JPEG)"),
        source,
    })?;
    Ok(image.into_rgb8())
}

fn decode_jpeg(bytes: &[u8], what: &str) -> Result<RgbImage> {
    check_jpeg_structure(bytes).map_err(|reason| {
        Error::invalid(
            what,
            format!("is a damaged JPEG ({reason}); export the image again"),
        )
    })?;
    let options = zune_core::options::DecoderOptions::default()
        .set_strict_mode(true)
        .set_max_width(MAX_IMAGE_SIDE as usize)
        .set_max_height(MAX_IMAGE_SIDE as usize)
        .jpeg_set_out_colorspace(zune_core::colorspace::ColorSpace::RGB);
    let mut decoder =
        zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(bytes), options);
    let pixels = decoder.decode().map_err(|e| {
        Error::invalid(
            what,
            format!("is a damaged JPEG ({e}); export the image again"),
        )
    })?;
    let Some(info) = decoder.info() else {
        return Err(Error::invalid(what, "is a JPEG without a frame header"));
    };
    let (width, height) = (u32::from(info.width), u32::from(info.height));
    check_dimensions(width, height)?;
    RgbImage::from_raw(width, height, pixels).ok_or_else(|| {
        Error::invalid(
            what,
            "is a JPEG whose decoded pixels do not fill its stated size; export the image again",
        )
    })
}

/// One image component of a JPEG frame: its id and sampling factors.
#[derive(Debug, Clone, Copy)]
struct FrameComponent {
    id: u8,
    h: u8,
    v: u8,
}

/// What the marker walk of [`check_jpeg_structure`] has seen so far.
#[derive(Debug, Default)]
struct JpegWalk {
    width: u32,
    height: u32,
    progressive: bool,
    components: Vec<FrameComponent>,
    /// The shortest code of each Huffman table, `[class][id]` (class 0: DC, 1: AC), in bits.
    min_code_bits: [[Option<u8>; 4]; 2],
    scans: usize,
}

/// Checks a JPEG's marker structure: every segment lies inside the file, a frame header
/// precedes the scans, each scan's entropy-coded data ends at a marker, the last one at the
/// end-of-image marker, and each sequential or first DC scan holds at least the bits its
/// blocks need (every block takes at least the shortest DC code, plus the shortest AC code in
/// a sequential scan). A truncated file or a header edited to claim a larger image fails here,
/// where a lenient decoder would pad the missing rows. Errors are plain descriptions.
pub fn check_jpeg_structure(bytes: &[u8]) -> std::result::Result<(), String> {
    if bytes.get(..2) != Some(&[0xFF, 0xD8][..]) {
        return Err("no start-of-image marker".into());
    }
    let mut walk = JpegWalk::default();
    let mut pos = 2usize;
    loop {
        // A marker: 0xFF, any fill 0xFF bytes, then the marker code.
        if bytes.get(pos) != Some(&0xFF) {
            return Err(format!("no marker at byte {pos} where one must be"));
        }
        while bytes.get(pos) == Some(&0xFF) {
            pos += 1;
        }
        let Some(&code) = bytes.get(pos) else {
            return Err("the file ends inside a marker".into());
        };
        pos += 1;
        match code {
            0xD9 => break,
            0x01 | 0xD0..=0xD7 => continue,
            _ => {}
        }
        let len = match bytes.get(pos..pos + 2) {
            Some(&[hi, lo]) => usize::from(u16::from_be_bytes([hi, lo])),
            _ => return Err("the file ends inside a segment header".into()),
        };
        let end = pos
            .checked_add(len)
            .filter(|&e| len >= 2 && e <= bytes.len());
        let Some(end) = end else {
            return Err(format!(
                "a segment at byte {pos} claims {len} bytes, past the end of the file"
            ));
        };
        let body = &bytes[pos + 2..end];
        pos = end;
        match code {
            0xC0..=0xC2 => walk.frame(body, code == 0xC2)?,
            0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => {
                return Err("lossless, hierarchical or arithmetic-coded JPEG is not supported; save it as a baseline or progressive JPEG".into())
            }
            0xC4 => walk.huffman_tables(body)?,
            0xDA => {
                let needed_bits = walk.scan_min_bits(body)?;
                let (data_bytes, next) = entropy_coded_len(bytes, pos)?;
                if (data_bytes as u64).saturating_mul(8) < needed_bits {
                    return Err(format!(
                        "scan {} holds {data_bytes} bytes of compressed data where the {} x {} image needs at least {}",
                        walk.scans,
                        walk.width,
                        walk.height,
                        needed_bits.div_ceil(8)
                    ));
                }
                pos = next;
            }
            _ => {}
        }
    }
    if walk.scans == 0 {
        return Err(
            "no image data (no start-of-scan marker) before the end-of-image marker".into(),
        );
    }
    Ok(())
}

impl JpegWalk {
    fn frame(&mut self, body: &[u8], progressive: bool) -> std::result::Result<(), String> {
        if !self.components.is_empty() {
            return Err("more than one frame header".into());
        }
        let (Some(&[_, h0, h1, w0, w1, n]), Some(rest)) = (body.get(..6), body.get(6..)) else {
            return Err("a frame header that is too short".into());
        };
        self.height = u32::from(u16::from_be_bytes([h0, h1]));
        self.width = u32::from(u16::from_be_bytes([w0, w1]));
        self.progressive = progressive;
        if self.width == 0 || self.height == 0 || n == 0 {
            return Err(format!(
                "a frame of {} x {} pixels with {n} components",
                self.width, self.height
            ));
        }
        if rest.len() < usize::from(n) * 3 {
            return Err("a frame header that lists fewer components than it claims".into());
        }
        for c in rest.chunks_exact(3).take(usize::from(n)) {
            let (h, v) = (c[1] >> 4, c[1] & 0x0F);
            if !(1..=4).contains(&h) || !(1..=4).contains(&v) {
                return Err(format!("component {} has sampling factors {h} x {v}", c[0]));
            }
            self.components.push(FrameComponent { id: c[0], h, v });
        }
        Ok(())
    }

    fn huffman_tables(&mut self, mut body: &[u8]) -> std::result::Result<(), String> {
        while !body.is_empty() {
            let Some((&tc_th, counts)) = body.split_first() else {
                break;
            };
            let (class, id) = (usize::from(tc_th >> 4), usize::from(tc_th & 0x0F));
            let Some(counts) = counts.get(..16) else {
                return Err("a Huffman table segment that is too short".into());
            };
            if class > 1 || id > 3 {
                return Err(format!("a Huffman table of class {class} and id {id}"));
            }
            let n_symbols: usize = counts.iter().map(|&c| usize::from(c)).sum();
            let min_bits = counts.iter().position(|&c| c > 0).map(|i| i as u8 + 1);
            self.min_code_bits[class][id] = min_bits;
            let Some(rest) = body.get(17 + n_symbols..) else {
                return Err("a Huffman table segment that is too short".into());
            };
            body = rest;
        }
        Ok(())
    }

    /// The fewest bits the entropy-coded data of the scan with header `body` can hold.
    fn scan_min_bits(&mut self, body: &[u8]) -> std::result::Result<u64, String> {
        self.scans += 1;
        if self.components.is_empty() {
            return Err("a scan before the frame header".into());
        }
        let Some((&n, rest)) = body.split_first() else {
            return Err("an empty scan header".into());
        };
        let n = usize::from(n);
        let (Some(selectors), Some(&[ss, _se, ah_al])) =
            (rest.get(..n * 2), rest.get(n * 2..n * 2 + 3))
        else {
            return Err("a scan header that is too short".into());
        };
        if n == 0 || n > 4 {
            return Err(format!("a scan of {n} components"));
        }
        // Only scans where every block must be coded give a bound: sequential scans, and the
        // first pass over the DC coefficients of a progressive image.
        let dc_first = self.progressive && ss == 0 && ah_al >> 4 == 0;
        if self.progressive && !dc_first {
            return Ok(0);
        }
        let h_max = u32::from(self.components.iter().map(|c| c.h).max().unwrap_or(1));
        let v_max = u32::from(self.components.iter().map(|c| c.v).max().unwrap_or(1));
        let mut bits_per_unit = 0u64;
        let mut single: Option<FrameComponent> = None;
        for sel in selectors.chunks_exact(2) {
            let Some(&comp) = self.components.iter().find(|c| c.id == sel[0]) else {
                return Err(format!("a scan of component {} not in the frame", sel[0]));
            };
            let (td, ta) = (usize::from(sel[1] >> 4), usize::from(sel[1] & 0x0F));
            let dc = self.min_code_bits[0]
                .get(td)
                .copied()
                .flatten()
                .unwrap_or(1);
            let ac = if self.progressive {
                0
            } else {
                self.min_code_bits[1]
                    .get(ta)
                    .copied()
                    .flatten()
                    .unwrap_or(1)
            };
            let blocks = if n == 1 {
                1
            } else {
                u64::from(comp.h) * u64::from(comp.v)
            };
            bits_per_unit += blocks * u64::from(dc + ac);
            single = Some(comp);
        }
        let units = match (n, single) {
            // A scan of one component codes its own blocks, not whole MCUs.
            (1, Some(c)) => {
                let w = (self.width * u32::from(c.h)).div_ceil(h_max);
                let h = (self.height * u32::from(c.v)).div_ceil(v_max);
                u64::from(w.div_ceil(8)) * u64::from(h.div_ceil(8))
            }
            _ => {
                u64::from(self.width.div_ceil(8 * h_max))
                    * u64::from(self.height.div_ceil(8 * v_max))
            }
        };
        Ok(units.saturating_mul(bits_per_unit))
    }
}

/// The number of data bytes of the entropy-coded segment starting at `start` (a stuffed
/// `0xFF 0x00` counts as one byte; restart markers are skipped) and where the marker that ends
/// it begins.
fn entropy_coded_len(bytes: &[u8], start: usize) -> std::result::Result<(usize, usize), String> {
    let mut data = 0usize;
    let mut pos = start;
    while pos < bytes.len() {
        if bytes[pos] != 0xFF {
            data += 1;
            pos += 1;
            continue;
        }
        match bytes.get(pos + 1) {
            Some(0x00) => {
                data += 1;
                pos += 2;
            }
            Some(0xD0..=0xD7) => pos += 2,
            Some(0xFF) => pos += 1,
            Some(_) => return Ok((data, pos)),
            None => break,
        }
    }
    Err("the compressed data stops without an end-of-image marker: the file is truncated".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg_of(width: u32, height: u32) -> Vec<u8> {
        let image = RgbImage::from_fn(width, height, |x, y| {
            image::Rgb([
                (x * 7 % 256) as u8,
                (y * 5 % 256) as u8,
                ((x ^ y) % 256) as u8,
            ])
        });
        let mut bytes = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
            .encode_image(&image)
            .expect("encode");
        bytes
    }

    /// The byte offset of the frame header's height field.
    fn sof_offset(bytes: &[u8]) -> usize {
        bytes
            .windows(2)
            .position(|w| w == [0xFF, 0xC0])
            .expect("a baseline frame header")
            + 5
    }

    #[test]
    fn a_whole_jpeg_decodes() {
        let bytes = jpeg_of(64, 48);
        check_jpeg_structure(&bytes).expect("intact");
        let image = decode_image(&bytes, "test").expect("decodes");
        assert_eq!(image.dimensions(), (64, 48));
    }

    #[test]
    fn a_truncated_jpeg_is_refused() {
        let bytes = jpeg_of(128, 128);
        for cut in [bytes.len() / 2, bytes.len() - 2, bytes.len() - 1] {
            let err = decode_image(&bytes[..cut], "half.jpg").expect_err("truncated");
            assert!(err.to_string().contains("damaged JPEG"), "{cut}: {err}");
        }
    }

    #[test]
    fn a_jpeg_header_claiming_more_pixels_is_refused() {
        let mut bytes = jpeg_of(16, 16);
        let at = sof_offset(&bytes);
        bytes[at..at + 4].copy_from_slice(&[0x10, 0x00, 0x10, 0x00]);
        let err = decode_image(&bytes, "edited.jpg").expect_err("too little data");
        assert!(err.to_string().contains("compressed data"), "{err}");
    }

    #[test]
    fn a_truncated_png_is_refused() {
        let image = RgbImage::from_fn(64, 64, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut bytes = Vec::new();
        image
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .expect("encode");
        assert!(decode_image(&bytes[..bytes.len() / 2], "half.png").is_err());
        assert!(decode_image(&bytes[..bytes.len() - 12], "no-end.png").is_err());
    }

    #[test]
    fn garbage_does_not_decode() {
        let err = decode_image(b"definitely not an image", "upload").expect_err("garbage");
        assert!(err.to_string().contains("PNG or JPEG"), "{err}");
        assert!(check_jpeg_structure(&[0xFF, 0xD8, 0xFF, 0xDA, 0xFF]).is_err());
    }

    #[test]
    fn files_over_the_limit_are_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("big.json");
        std::fs::write(&path, vec![b' '; 100]).expect("write");
        assert!(read_file_limited(&path, 100, "x").is_ok());
        let err = read_file_limited(&path, 99, "the preference context").expect_err("too big");
        assert!(err.to_string().contains("limit"), "{err}");
    }
}
