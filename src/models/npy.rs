//! numpy's `.npy` arrays (the entries of an `.npz` file, which Chainer's
//! `serializers.save_npz` writes) read into tensors: format versions 1 to 3, little-endian
//! or single-byte numbers (`<f4`, `<f8`, `<f2`, `<i8`, `<i4`, `<i2`, `|i1`, `|u1`, `|b1`,
//! `<u4`), C or Fortran order. Arrays of Python objects (`|O`, pickled) are refused: they would
//! need running the pickle. And the other way, [`save_npz`]: tensors as the npz Chainer's
//! `serializers.load_npz` reads.

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use std::io::Write;
use std::path::Path;

/// The bytes of `t` as a version-1 `.npy` array of little-endian f32 (`<f4`, C order), its
/// header padded to a multiple of 64 bytes as numpy writes it.
pub fn npy_bytes(t: &Tensor) -> anyhow::Result<Vec<u8>> {
    let values: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let shape = match t.dims() {
        [n] => format!("({n},)"),
        dims => format!("({})", dims.iter().map(usize::to_string).collect::<Vec<_>>().join(", ")),
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
    let unpadded = 10 + header.len() + 1;
    header += &" ".repeat(unpadded.next_multiple_of(64) - unpadded);
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&u16::try_from(header.len())?.to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend(values.iter().flat_map(|v| v.to_le_bytes()));
    Ok(bytes)
}

/// Writes `tensors` to `path` as Chainer's `serializers.save_npz` does (one `<path>.npy` per
/// parameter, its name's `.` read as `/`: `enc0.W` → `enc0/W.npy`), atomically; the values
/// as f32.
pub fn save_npz(path: &Path, tensors: &[(String, Tensor)]) -> anyhow::Result<()> {
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, t) in tensors {
        zip.start_file(format!("{}.npy", name.replace('.', "/")), options)?;
        zip.write_all(&npy_bytes(t).with_context(|| format!("{}: entry {name}", path.display()))?)?;
    }
    let bytes = zip.finish()?.into_inner();
    crate::common::write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

/// The array in the bytes of one `.npy` file, as a CPU tensor (16-bit and 32-bit integers
/// and booleans widened to `i64` and `u8`).
pub fn read_npy(bytes: &[u8]) -> Result<Tensor, String> {
    let magic = b"\x93NUMPY";
    if bytes.len() < 10 || &bytes[..6] != magic {
        return Err("not a .npy array (no \\x93NUMPY magic)".into());
    }
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        v => return Err(format!(".npy format version {v} (1 to 3 are read)")),
    };
    let header = bytes.get(start..start + header_len).ok_or("the .npy header is cut short (truncated?)")?;
    let header = std::str::from_utf8(header).map_err(|_| "the .npy header is not text")?;
    let descr = header_value(header, "descr").ok_or("the .npy header has no 'descr'")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let fortran = header_value(header, "fortran_order").ok_or("the .npy header has no 'fortran_order'")? == "True";
    let shape = parse_shape(header_value(header, "shape").ok_or("the .npy header has no 'shape'")?)?;
    let (dtype, width) = match descr {
        "<f4" => (DType::F32, 4),
        "<f8" => (DType::F64, 8),
        "<f2" => (DType::F16, 2),
        "<i8" => (DType::I64, 8),
        "<u4" => (DType::U32, 4),
        "|u1" | "|b1" => (DType::U8, 1),
        "<i4" | "<i2" | "|i1" => (DType::I64, descr[2..].parse::<usize>().expect("a width")),
        "|O" => return Err("an array of Python objects (|O): refused, reading it would run a pickle".into()),
        other => return Err(format!("numbers of type {other} (little-endian floats and integers are read)")),
    };
    let (count, size) = element_count(&shape)
        .and_then(|n| Some((n, n.checked_mul(width)?)))
        .ok_or("the .npy shape has more values than memory can hold (damaged?)")?;
    let data = &bytes[start + header_len..];
    if data.len() < size {
        return Err(format!("{} bytes of data for {count} values of {descr} ({size} needed; truncated?)", data.len()));
    }
    let data = &data[..size];
    let stored: Vec<usize> = if fortran { shape.iter().rev().copied().collect() } else { shape.clone() };
    let t = if dtype == DType::I64 && width < 8 {
        let values: Vec<i64> = data
            .chunks_exact(width)
            .map(|c| match width {
                4 => i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64,
                2 => i16::from_le_bytes([c[0], c[1]]) as i64,
                _ => c[0] as i8 as i64,
            })
            .collect();
        Tensor::from_vec(values, stored.as_slice(), &Device::Cpu)
    } else {
        Tensor::from_raw_buffer(data, dtype, &stored, &Device::Cpu)
    }
    .map_err(|e| e.to_string())?;
    if fortran && shape.len() > 1 {
        let reversed: Vec<usize> = (0..shape.len()).rev().collect();
        return t.permute(reversed).and_then(|t| t.contiguous()).map_err(|e| e.to_string());
    }
    Ok(t)
}

/// The text of `key`'s value in the header dict `{'descr': '<f4', 'fortran_order': False,
/// 'shape': (3, 4), }`.
fn header_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') { rest.find(')')? + 1 } else { rest.find([',', '}']).unwrap_or(rest.len()) };
    Some(rest[..end].trim())
}

fn parse_shape(text: &str) -> Result<Vec<usize>, String> {
    let inner = text.strip_prefix('(').and_then(|t| t.strip_suffix(')')).ok_or_else(|| format!("shape {text}"))?;
    inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.trim_end_matches('L').parse::<usize>().map_err(|_| format!("shape {text}")))
        .collect()
}

/// The number of values of an array of `shape`; `None` when it overflows (a damaged file).
pub(super) fn element_count(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(descr: &str, fortran: bool, shape: &str, data: &[u8]) -> Vec<u8> {
        let mut header =
            format!("{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}", fortran_text(fortran));
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out
    }

    fn fortran_text(f: bool) -> &'static str {
        if f {
            "True"
        } else {
            "False"
        }
    }

    #[test]
    fn arrays_read_in_c_and_fortran_order() {
        let data: Vec<u8> = [1f32, 2., 3., 4., 5., 6.].iter().flat_map(|v| v.to_le_bytes()).collect();
        let c = read_npy(&npy("<f4", false, "(2, 3)", &data)).unwrap();
        assert_eq!(c.to_vec2::<f32>().unwrap(), [[1., 2., 3.], [4., 5., 6.]]);
        let f = read_npy(&npy("<f4", true, "(2, 3)", &data)).unwrap();
        assert_eq!(f.to_vec2::<f32>().unwrap(), [[1., 3., 5.], [2., 4., 6.]]);
        let scalar = read_npy(&npy("<i4", false, "()", &7i32.to_le_bytes())).unwrap();
        assert_eq!((scalar.dims().len(), scalar.to_scalar::<i64>().unwrap()), (0, 7));
    }

    #[test]
    fn written_arrays_read_back() {
        for dims in [vec![3usize], vec![2, 3], vec![4, 1, 2, 2]] {
            let n: usize = dims.iter().product();
            let t = Tensor::from_vec(
                (0..n).map(|i| i as f32 * 0.5 - 1.0).collect::<Vec<_>>(),
                dims.as_slice(),
                &Device::Cpu,
            )
            .unwrap();
            let bytes = npy_bytes(&t).unwrap();
            let header_end = 10 + u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
            assert_eq!(header_end % 64, 0, "{dims:?}");
            let back = read_npy(&bytes).unwrap();
            assert_eq!(back.dims(), t.dims());
            assert_eq!(
                back.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
            );
        }
    }

    #[test]
    fn objects_and_short_data_are_refused() {
        assert!(read_npy(&npy("|O", false, "(1,)", &[0; 8])).unwrap_err().contains("refused"));
        let huge = format!("({}, {})", usize::MAX / 2, 4);
        assert!(read_npy(&npy("<f4", false, &huge, &[0; 8])).unwrap_err().contains("more values than memory"));
        assert!(read_npy(&npy("<f4", false, "(4,)", &[0; 8])).unwrap_err().contains("truncated"));
        assert!(read_npy(b"PK\x03\x04 not an array").unwrap_err().contains("magic"));
    }
}
