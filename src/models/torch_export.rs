//! Writing weights as PyTorch saves a `state_dict`, so that `torch.load(path)` gives an
//! `OrderedDict` of CPU float32 tensors that `model.load_state_dict` takes.
//!
//! The file is what `torch.save(model.state_dict(), path)` writes: a zip (entries stored,
//! not compressed, each record 64-byte aligned) holding `archive/data.pkl`, a protocol-2
//! pickle of the `OrderedDict` whose tensors are `torch._utils._rebuild_tensor_v2` calls on
//! persistent storages, the storages' raw little-endian values as `archive/data/<n>`, and
//! `archive/version` and `archive/byteorder`. The pickle names only `collections.OrderedDict`,
//! `torch._utils._rebuild_tensor_v2` and `torch.FloatStorage`.

use anyhow::Context;
use candle_core::{DType, Tensor};
use std::io::Write;
use std::path::Path;

/// The folder inside the zip that holds the records (PyTorch takes any name).
const ARCHIVE: &str = "archive";

/// Writes `tensors` (name → tensor, in this order) to `path` as a PyTorch state dict,
/// atomically: the values are converted to f32 on the CPU.
pub fn save_state_dict(path: &Path, tensors: &[(String, Tensor)]) -> anyhow::Result<()> {
    let bytes = state_dict_bytes(tensors).with_context(|| format!("serialising {}", path.display()))?;
    crate::common::write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

/// The bytes of the state-dict zip of `tensors`.
fn state_dict_bytes(tensors: &[(String, Tensor)]) -> anyhow::Result<Vec<u8>> {
    let mut pickle = Pickle::new();
    let mut storages = Vec::with_capacity(tensors.len());
    pickle.global("collections", "OrderedDict");
    pickle.op(EMPTY_TUPLE).op(REDUCE).op(MARK);
    for (key, (name, tensor)) in tensors.iter().enumerate() {
        let values: Vec<f32> = tensor.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        pickle.string(name);
        pickle.tensor(&key.to_string(), tensor.dims(), values.len());
        storages.push(values);
    }
    pickle.op(SETITEMS).op(STOP);

    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored).with_alignment(64);
    let mut entry = |name: &str, bytes: &[u8]| -> anyhow::Result<()> {
        zip.start_file(format!("{ARCHIVE}/{name}"), options)?;
        zip.write_all(bytes)?;
        Ok(())
    };
    entry("data.pkl", &pickle.bytes)?;
    entry("byteorder", b"little")?;
    for (key, values) in storages.iter().enumerate() {
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        entry(&format!("data/{key}"), &raw)?;
    }
    entry("version", b"3\n")?;
    Ok(zip.finish()?.into_inner())
}

// The pickle opcodes this writer uses (protocol 2).
const PROTO: u8 = 0x80;
const GLOBAL: u8 = b'c';
const EMPTY_TUPLE: u8 = b')';
const MARK: u8 = b'(';
const TUPLE: u8 = b't';
const REDUCE: u8 = b'R';
const SETITEMS: u8 = b'u';
const BINUNICODE: u8 = b'X';
const BININT: u8 = b'J';
const LONG1: u8 = 0x8a;
const BINPERSID: u8 = b'Q';
const NEWFALSE: u8 = 0x89;
const STOP: u8 = b'.';

/// A pickle being written.
struct Pickle {
    bytes: Vec<u8>,
}

impl Pickle {
    fn new() -> Self {
        Pickle { bytes: vec![PROTO, 2] }
    }

    fn op(&mut self, op: u8) -> &mut Self {
        self.bytes.push(op);
        self
    }

    fn global(&mut self, module: &str, name: &str) {
        self.bytes.push(GLOBAL);
        self.bytes.extend_from_slice(format!("{module}\n{name}\n").as_bytes());
    }

    fn string(&mut self, s: &str) {
        self.bytes.push(BINUNICODE);
        self.bytes.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.bytes.extend_from_slice(s.as_bytes());
    }

    fn int(&mut self, v: usize) {
        match i32::try_from(v) {
            Ok(v) => {
                self.bytes.push(BININT);
                self.bytes.extend_from_slice(&v.to_le_bytes());
            }
            Err(_) => {
                // LONG1: 8 bytes, little-endian two's complement (sizes past 2^31 - 1).
                self.bytes.extend_from_slice(&[LONG1, 8]);
                self.bytes.extend_from_slice(&(v as i64).to_le_bytes());
            }
        }
    }

    fn ints(&mut self, vs: impl IntoIterator<Item = usize>) {
        self.op(MARK);
        for v in vs {
            self.int(v);
        }
        self.op(TUPLE);
    }

    /// `_rebuild_tensor_v2(storage, 0, size, contiguous stride, False, OrderedDict())` on the
    /// float storage `key` of `numel` values.
    fn tensor(&mut self, key: &str, dims: &[usize], numel: usize) {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.op(MARK);
        self.op(MARK);
        self.string("storage");
        self.global("torch", "FloatStorage");
        self.string(key);
        self.string("cpu");
        self.int(numel);
        self.op(TUPLE).op(BINPERSID);
        self.int(0);
        self.ints(dims.iter().copied());
        let strides: Vec<usize> = (0..dims.len()).map(|i| dims[i + 1..].iter().product()).collect();
        self.ints(strides);
        self.op(NEWFALSE);
        self.global("collections", "OrderedDict");
        self.op(EMPTY_TUPLE).op(REDUCE);
        self.op(TUPLE).op(REDUCE);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn a_state_dict_reads_back_through_candles_pytorch_reader() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.pt");
        let a = Tensor::arange(0f32, 24.0, &Device::Cpu).unwrap().reshape((2, 3, 4)).unwrap();
        let b = Tensor::new(&[1.5f32, -2.0], &Device::Cpu).unwrap();
        save_state_dict(&path, &[("layer.weight".into(), a.clone()), ("layer.bias".into(), b.clone())]).unwrap();
        let read: std::collections::BTreeMap<String, Tensor> =
            candle_core::pickle::read_all(&path).unwrap().into_iter().collect();
        assert_eq!(read.keys().collect::<Vec<_>>(), ["layer.bias", "layer.weight"]);
        assert_eq!(read["layer.weight"].to_vec3::<f32>().unwrap(), a.to_vec3::<f32>().unwrap());
        assert_eq!(read["layer.bias"].to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
    }
}
