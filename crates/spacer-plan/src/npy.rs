//! A minimal reader and writer for NumPy `.npy` files holding one 2-D float array.
//!
//! Format (NumPy's `format.py` documents it): the magic bytes `\x93NUMPY`, a major and minor
//! version byte, the header length (u16 little-endian for version 1, u32 for versions 2 and 3),
//! then an ASCII Python dict literal `{'descr': '<f4', 'fortran_order': False, 'shape': (H, W), }`
//! padded with spaces and a final newline so that the data starts on a 64-byte boundary, then
//! the raw array data. We write version 1.0 little-endian `<f4`; we read `<f4`, `>f4`, `<f8`
//! and `>f8`, C or Fortran order, 2-D.

use std::io::Write;

const MAGIC: &[u8] = b"\x93NUMPY";

/// Serialises a row-major `height x width` f32 array as `.npy` version 1.0.
pub(crate) fn write_npy_f32(
    out: &mut impl Write,
    height: usize,
    width: usize,
    data: &[f32],
) -> std::io::Result<()> {
    let dict =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({height}, {width}), }}");
    // Total header (magic 6 + version 2 + len 2 + dict + padding + newline) is a multiple of 64.
    let unpadded = MAGIC.len() + 2 + 2 + dict.len() + 1;
    let padding = (64 - unpadded % 64) % 64;
    let header_len = dict.len() + padding + 1;
    let header_len_u16 = u16::try_from(header_len)
        .map_err(|_| std::io::Error::other("npy header longer than 65535 bytes"))?;
    let data_len = height
        .checked_mul(width)
        .filter(|&n| n == data.len())
        .and_then(|n| n.checked_mul(4))
        .ok_or_else(|| std::io::Error::other("npy shape does not match the data"))?;
    let mut buf = Vec::with_capacity(unpadded + padding + data_len);
    buf.extend_from_slice(MAGIC);
    buf.extend_from_slice(&[1, 0]);
    buf.extend_from_slice(&header_len_u16.to_le_bytes());
    buf.extend_from_slice(dict.as_bytes());
    buf.extend(std::iter::repeat_n(b' ', padding));
    buf.push(b'\n');
    for v in data {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    out.write_all(&buf)
}

/// A decoded 2-D array: `(height, width, row-major values)`.
pub(crate) type Array2 = (usize, usize, Vec<f32>);

/// Parses a `.npy` file holding a 2-D float array. Errors are plain descriptions.
pub(crate) fn read_npy_2d(bytes: &[u8]) -> Result<Array2, String> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err("missing the \\x93NUMPY magic bytes".into());
    }
    let major = bytes[6];
    let (header_len, header_start): (usize, usize) = match major {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated header".into());
            }
            let len = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
            (usize::try_from(len).map_err(|_| "header too long")?, 12)
        }
        v => return Err(format!("unsupported npy version {v}")),
    };
    let data_start = header_start
        .checked_add(header_len)
        .ok_or("header length overflows")?;
    let Some(header_bytes) = bytes.get(header_start..data_start) else {
        return Err("truncated header".into());
    };
    let header = std::str::from_utf8(header_bytes).map_err(|_| "header is not text")?;
    let descr = dict_value(header, "descr").ok_or("header has no 'descr'")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let (little, width_bytes) = match descr {
        "<f4" | "=f4" | "f4" => (true, 4),
        ">f4" => (false, 4),
        "<f8" | "=f8" | "f8" => (true, 8),
        ">f8" => (false, 8),
        other => {
            return Err(format!(
                "dtype {other} is not supported; save the costs as float32 (np.float32)"
            ))
        }
    };
    let fortran = match dict_value(header, "fortran_order").map(str::trim) {
        Some("False") => false,
        Some("True") => true,
        _ => return Err("header has no valid 'fortran_order'".into()),
    };
    let shape = dict_value(header, "shape").ok_or("header has no 'shape'")?;
    let dims: Vec<usize> = shape
        .trim()
        .trim_start_matches('(')
        .trim_end_matches(')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad shape entry {s:?}"))
        })
        .collect::<Result<_, _>>()?;
    let [height, width] = dims[..] else {
        return Err(format!(
            "array has shape {dims:?}; a costmap must be 2-D (height, width)"
        ));
    };
    let n = height
        .checked_mul(width)
        .ok_or_else(|| format!("shape ({height}, {width}) overflows; the header is damaged"))?;
    let expected = n
        .checked_mul(width_bytes)
        .ok_or_else(|| format!("shape ({height}, {width}) overflows; the header is damaged"))?;
    let payload = bytes.get(data_start..).unwrap_or_default();
    if payload.len() != expected {
        return Err(format!(
            "expected {expected} data bytes for shape ({height}, {width}), found {}",
            payload.len()
        ));
    }
    let mut values: Vec<f32> = payload
        .chunks_exact(width_bytes)
        .map(|c| match (width_bytes, little) {
            (4, true) => f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
            (4, false) => f32::from_be_bytes([c[0], c[1], c[2], c[3]]),
            (_, true) => {
                f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
            }
            (_, false) => {
                f64::from_be_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
            }
        })
        .collect();
    if fortran {
        // `n` values arrived (checked above), so every index below is under `n`.
        let mut row_major = vec![0.0; n];
        for (i, &v) in values.iter().enumerate() {
            let (x, y) = (i / height, i % height);
            if let Some(slot) = row_major.get_mut(y * width + x) {
                *slot = v;
            }
        }
        values = row_major;
    }
    Ok((height, width, values))
}

/// The raw text of `key`'s value in a Python dict literal (up to the next top-level comma).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pos = header
        .find(&format!("'{key}'"))
        .or_else(|| header.find(&format!("\"{key}\"")))?;
    let rest = header.get(pos + key.len() + 2..)?;
    let rest = rest.trim_start().strip_prefix(':')?.trim_start();
    let mut depth = 0usize;
    for (i, ch) in rest.char_indices() {
        match ch {
            '(' => depth += 1,
            ')' => depth = depth.saturating_sub(1),
            ',' | '}' if depth == 0 => return Some(rest[..i].trim()),
            _ => {}
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn replace_bytes(buf: &[u8], from: &[u8], to: &[u8]) -> Vec<u8> {
        let mut out = buf.to_vec();
        let pos = buf
            .windows(from.len())
            .position(|w| w == from)
            .expect("pattern present");
        out[pos..pos + to.len()].copy_from_slice(to);
        out
    }

    #[test]
    fn round_trip_and_alignment() {
        let data = [0.0f32, 1.5, f32::INFINITY, 3.25, 4.0, 5.0];
        let mut buf = Vec::new();
        write_npy_f32(&mut buf, 2, 3, &data).expect("write to a vec");
        assert_eq!((buf.len() - data.len() * 4) % 64, 0);
        let (h, w, back) = read_npy_2d(&buf).expect("read back");
        assert_eq!((h, w), (2, 3));
        assert_eq!(back, data);
    }

    #[test]
    fn rejects_wrong_dtype_and_dims() {
        let mut buf = Vec::new();
        write_npy_f32(&mut buf, 2, 2, &[0.0; 4]).expect("write");
        let patched = replace_bytes(&buf, b"<f4", b"<i4");
        let err = read_npy_2d(&patched).expect_err("int dtype");
        assert!(err.contains("float32"), "{err}");
        assert!(read_npy_2d(b"not a npy file").is_err());
    }

    /// A header with the given shape text and no data.
    fn with_shape(shape: &str, fortran: &str) -> Vec<u8> {
        let dict = format!("{{'descr': '<f4', 'fortran_order': {fortran}, 'shape': {shape}, }}\n");
        let mut buf = MAGIC.to_vec();
        buf.extend_from_slice(&[1, 0]);
        buf.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        buf.extend_from_slice(dict.as_bytes());
        buf
    }

    #[test]
    fn an_overflowing_shape_is_an_error() {
        for fortran in ["True", "False"] {
            // height * width fits in usize, times 4 bytes does not.
            let shape = format!("({}, 2)", usize::MAX / 4);
            let err = read_npy_2d(&with_shape(&shape, fortran)).expect_err("overflow");
            assert!(err.contains("overflows"), "{err}");
            let shape = format!("({}, {})", usize::MAX, usize::MAX);
            assert!(read_npy_2d(&with_shape(&shape, fortran)).is_err());
        }
        let mut huge_header = MAGIC.to_vec();
        huge_header.extend_from_slice(&[2, 0]);
        huge_header.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(read_npy_2d(&huge_header).is_err());
    }

    #[test]
    fn reads_fortran_order() {
        let mut buf = Vec::new();
        // Column-major data for [[1, 2, 3], [4, 5, 6]].
        write_npy_f32(&mut buf, 2, 3, &[1.0, 4.0, 2.0, 5.0, 3.0, 6.0]).expect("write");
        let patched = replace_bytes(&buf, b"False", b"True ");
        let (_, _, values) = read_npy_2d(&patched).expect("fortran order");
        assert_eq!(values, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }
}
