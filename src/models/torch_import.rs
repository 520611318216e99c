//! Loading trained weights into a model, name for name, from the files the study's authors
//! and PyTorch users write:
//!
//! - **PyTorch's zip** (`torch.save`, PyTorch 1.6 and later): `<archive>/data.pkl`, a pickle
//!   whose persistent ids name the storages `<archive>/data/<key>`. It may hold a state dict
//!   (`torch.save(model.state_dict(), path)`), a whole module (`torch.save(model, path)`, as
//!   the authors' MLP, MLP-AC, ACTP and PMN trainers do: the parameters and buffers are
//!   collected by attribute path, `lstm1.weight_ih_l0`, exactly the names of its state dict),
//!   or a dict of modules and settings (SVG's `{'encoder': ..., 'decoder': ..., 'features':
//!   [...]}`: the modules' entries under their keys, `encoder.c1.main.0.weight`; entries that
//!   hold no tensor are settings, skipped). The pickle is read by [`super::pickle`], which
//!   never runs anything: an unknown class is data. Tensors saved on a GPU load on the CPU.
//! - **numpy's npz** (Chainer's `serializers.save_npz`, the authors' CDNA): one array per
//!   entry, its path with `/` read as `.` (`enc0/W` → `enc0.W`).
//! - **safetensors** (such as the weight store's own `best.safetensors`).
//!
//! A `module.` prefix on every name (a model saved from `nn.DataParallel`) is dropped.

use super::model::Model;
use super::npy::read_npy;
use super::pickle::{self, Global, Value};
use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::Path;

/// What a loaded checkpoint was and what of it the model did not take.
#[derive(Debug, Clone, PartialEq)]
pub struct Imported {
    /// The file's layout, e.g. `a whole module (__main__.ACTP)`.
    pub layout: String,
    /// Entries the model has no variable for that are known to be unused (the authors' PMN
    /// `encoder`, batch norm's `num_batches_tracked`), sorted.
    pub ignored: Vec<String>,
    /// Top-level entries that hold no tensor (SVG's `features`), skipped.
    pub settings: Vec<String>,
}

/// The tensors of a checkpoint file, by name, and how the file held them.
#[derive(Debug)]
pub struct Checkpoint {
    /// The file's layout, e.g. `a state dict` or `a dict of modules (encoder, decoder)`.
    pub layout: String,
    /// Every tensor, by its state-dict name, on the CPU in the file's dtype.
    pub tensors: BTreeMap<String, Tensor>,
    /// Top-level entries that hold no tensor, skipped.
    pub settings: Vec<String>,
}

/// Copies the tensors of the checkpoint at `path` ([`read_checkpoint`]) into `model`'s
/// variables.
///
/// Every variable must be present with the same shape, and the file must hold nothing else
/// but the entries known to be unused ([`Model::unused_checkpoint_entries`], with their
/// shapes, and batch norm's `<name>.num_batches_tracked` beside a `<name>.running_mean` of
/// the model), which are listed in [`Imported::ignored`]. Otherwise the error names the file
/// and lists the missing and unexpected names, or each entry whose shape differs with both
/// shapes, and the model is left unchanged. Tensors are converted to the variables' dtype and
/// device.
pub fn load_state_dict(model: &dyn Model, path: &Path) -> anyhow::Result<Imported> {
    let name = &model.info().name;
    let varmap = model.varmap().with_context(|| format!("model {name} has no parameters to load"))?;
    let Checkpoint { layout, tensors, settings } = read_checkpoint(path)?;
    let unused: HashMap<String, Vec<usize>> = model.unused_checkpoint_entries().into_iter().collect();
    let data = varmap.data().lock().expect("varmap lock");

    let mut missing: Vec<&str> = data.keys().filter(|k| !tensors.contains_key(*k)).map(|k| k.as_str()).collect();
    let (mut ignored, mut extra, mut mismatched) = (Vec::new(), Vec::new(), Vec::new());
    for (entry, t) in tensors.iter().filter(|(k, _)| !data.contains_key(*k)) {
        if let Some(shape) = unused.get(entry) {
            if shape.as_slice() != t.dims() {
                mismatched.push(format!("{entry}: the authors' unused entry has {shape:?}, the file {:?}", t.dims()));
            }
            ignored.push(entry.clone());
        } else if is_batch_norm_counter(entry, t, |k| data.contains_key(k)) {
            ignored.push(entry.clone());
        } else {
            extra.push(entry.as_str());
        }
    }
    if !missing.is_empty() || !extra.is_empty() {
        missing.sort();
        anyhow::bail!(
            "{} ({layout}) does not fit model {name}: missing {}; unexpected {}",
            path.display(),
            list(&missing),
            list(&extra)
        );
    }
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    mismatched.extend(names.iter().filter(|n| tensors[n.as_str()].dims() != data[n.as_str()].dims()).map(|n| {
        format!("{n}: the model has {:?}, the file {:?}", data[n.as_str()].dims(), tensors[n.as_str()].dims())
    }));
    anyhow::ensure!(
        mismatched.is_empty(),
        "{} ({layout}) does not fit model {name}: shapes differ for {}",
        path.display(),
        mismatched.join("; ")
    );
    let mut converted = Vec::with_capacity(data.len());
    for pname in names {
        let (t, var) = (&tensors[pname], &data[pname]);
        anyhow::ensure!(t.dtype().is_float(), "{}: entry {pname} is {:?}, not a float", path.display(), t.dtype());
        converted.push((var, t.to_dtype(var.dtype())?.to_device(var.device())?));
    }
    for (var, t) in converted {
        var.set(&t)?;
    }
    ignored.sort();
    Ok(Imported { layout, ignored, settings })
}

/// Batch norm's count of training batches (`<name>.num_batches_tracked`, one integer) beside
/// a batch norm of the model (`<name>.running_mean`): PyTorch uses it only when momentum is
/// unset, which no model of the study does.
fn is_batch_norm_counter(entry: &str, t: &Tensor, model_has: impl Fn(&str) -> bool) -> bool {
    entry
        .strip_suffix(".num_batches_tracked")
        .is_some_and(|stem| t.elem_count() == 1 && !t.dtype().is_float() && model_has(&format!("{stem}.running_mean")))
}

/// Reads every tensor of a checkpoint file: a `.safetensors` file by its extension, else a
/// PyTorch zip or a numpy npz by its contents. Errors name the file and, where one is at
/// fault, the entry.
pub fn read_checkpoint(path: &Path) -> anyhow::Result<Checkpoint> {
    let is_safetensors = path.extension().is_some_and(|e| e == "safetensors");
    let mut ckpt = if is_safetensors {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)
            .with_context(|| format!("reading safetensors file {}", path.display()))?;
        Checkpoint { layout: "a safetensors file".into(), tensors: tensors.into_iter().collect(), settings: Vec::new() }
    } else {
        read_zip(path)?
    };
    anyhow::ensure!(!ckpt.tensors.is_empty(), "{} ({}) holds no tensor", path.display(), ckpt.layout);
    if ckpt.tensors.keys().all(|k| k.starts_with("module.")) {
        let tensors = std::mem::take(&mut ckpt.tensors);
        ckpt.tensors = tensors.into_iter().map(|(k, t)| (k["module.".len()..].to_string(), t)).collect();
    }
    Ok(ckpt)
}

/// A PyTorch zip or a numpy npz.
fn read_zip(path: &Path) -> anyhow::Result<Checkpoint> {
    let file = std::fs::File::open(path).with_context(|| format!("reading checkpoint {}", path.display()))?;
    let mut head = [0u8; 4];
    let n = (&file).read(&mut head).with_context(|| format!("reading checkpoint {}", path.display()))?;
    if n >= 2 && head[0] == 0x80 {
        anyhow::bail!(
            "{}: a bare pickle, PyTorch's legacy format (torch.save before PyTorch 1.6), which is not read; \
             re-save it with PyTorch 1.6 or later",
            path.display()
        );
    }
    anyhow::ensure!(
        head[..n] == *b"PK\x03\x04",
        "{}: not a checkpoint (neither a PyTorch zip, a numpy npz nor a .safetensors file)",
        path.display()
    );
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| anyhow::anyhow!("{}: not a readable zip archive (truncated or damaged?): {e}", path.display()))?;
    let names: Vec<String> = zip
        .file_names()
        .map(|n| n.map(|n| n.into_owned()))
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("{}: an entry name that cannot be read: {e}", path.display()))?;
    let mut pkls: Vec<&String> = names.iter().filter(|n| *n == "data.pkl" || n.ends_with("/data.pkl")).collect();
    pkls.sort();
    match pkls.as_slice() {
        [pkl] => {
            let prefix = pkl.strip_suffix("data.pkl").unwrap_or_default().to_string();
            read_torch_zip(path, &mut zip, &prefix)
        }
        [] if !names.is_empty() && names.iter().all(|n| n.ends_with(".npy")) => read_npz(path, &mut zip, &names),
        [] => anyhow::bail!(
            "{}: a zip that is neither PyTorch's (no data.pkl) nor a numpy npz; it holds {}",
            path.display(),
            names.iter().take(8).cloned().collect::<Vec<_>>().join(", ")
        ),
        many => anyhow::bail!(
            "{}: a zip with {} pickles ({}), not one saved model",
            path.display(),
            many.len(),
            many.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
        ),
    }
}

type Zip = zip::ZipArchive<std::io::BufReader<std::fs::File>>;

/// Reads the zip entry `name` whole (at most `limit` bytes).
fn zip_entry(path: &Path, zip: &mut Zip, name: &str, limit: u64) -> anyhow::Result<Vec<u8>> {
    let mut f = zip.by_name(name).map_err(|e| anyhow::anyhow!("{}: entry {name}: {e}", path.display()))?;
    let mut out = Vec::with_capacity(f.size().min(limit).min(1 << 26) as usize);
    (&mut f)
        .take(limit)
        .read_to_end(&mut out)
        .map_err(|e| anyhow::anyhow!("{}: entry {name}: {e} (truncated or damaged?)", path.display()))?;
    Ok(out)
}

/// The largest `data.pkl` read (it holds no tensor data, only structure).
const PICKLE_LIMIT: u64 = 1 << 30;

fn read_torch_zip(path: &Path, zip: &mut Zip, prefix: &str) -> anyhow::Result<Checkpoint> {
    let pkl_name = format!("{prefix}data.pkl");
    if let Ok(order) = zip_entry(path, zip, &format!("{prefix}byteorder"), 64) {
        anyhow::ensure!(
            order == b"little",
            "{}: entry {prefix}byteorder: tensors stored {:?}-endian (little-endian is read)",
            path.display(),
            String::from_utf8_lossy(&order)
        );
    }
    let bytes = zip_entry(path, zip, &pkl_name, PICKLE_LIMIT)?;
    let root = pickle::read(&bytes).map_err(|e| anyhow::anyhow!("{}: entry {pkl_name}: {e}", path.display()))?;
    let found = find_tensors(&root).map_err(|e| anyhow::anyhow!("{}: {pkl_name}: {e}", path.display()))?;
    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    let mut tensors = BTreeMap::new();
    for (name, r) in found.tensors {
        let storage_name = format!("{prefix}data/{}", r.storage.key);
        if !storages.contains_key(&r.storage.key) {
            let limit = (r.storage.numel as u64).saturating_mul(r.storage.width as u64);
            let bytes = zip_entry(path, zip, &storage_name, limit)
                .with_context(|| format!("{}: the storage of entry {name}", path.display()))?;
            storages.insert(r.storage.key.clone(), bytes);
        }
        let t = r
            .materialize(&storages[&r.storage.key])
            .map_err(|e| anyhow::anyhow!("{}: entry {name} (storage {storage_name}): {e}", path.display()))?;
        tensors.insert(name, t);
    }
    Ok(Checkpoint { layout: found.layout, tensors, settings: found.settings })
}

fn read_npz(path: &Path, zip: &mut Zip, names: &[String]) -> anyhow::Result<Checkpoint> {
    let mut tensors = BTreeMap::new();
    for entry in names {
        let bytes = zip_entry(path, zip, entry, u64::MAX)?;
        let t = read_npy(&bytes).map_err(|e| anyhow::anyhow!("{}: entry {entry}: {e}", path.display()))?;
        let name = entry.trim_end_matches(".npy").trim_start_matches('/').replace('/', ".");
        tensors.insert(name, t);
    }
    Ok(Checkpoint { layout: "a numpy npz (Chainer's save_npz)".into(), tensors, settings: Vec::new() })
}

// ---- From the pickle's data tree to tensors -------------------------------------------------

/// A storage a tensor views: its key in `<archive>/data/`, element type and count.
#[derive(Debug, Clone)]
struct StorageRef {
    key: String,
    dtype: DType,
    width: usize,
    numel: usize,
}

/// A tensor as the pickle describes it: a strided view of a storage.
#[derive(Debug, Clone)]
struct TensorRef {
    storage: StorageRef,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

impl TensorRef {
    /// The tensor's values gathered from the storage's bytes.
    fn materialize(&self, bytes: &[u8]) -> Result<Tensor, String> {
        let w = self.storage.width;
        let have = bytes.len() / w;
        if have < self.storage.numel {
            return Err(format!("{have} of its {} values are there (truncated?)", self.storage.numel));
        }
        let count = super::npy::element_count(&self.shape).ok_or("a shape with more values than memory can hold")?;
        if count > 0 {
            let last = (self.shape.iter().zip(&self.stride))
                .try_fold(self.offset, |at, (d, s)| at.checked_add((d - 1).checked_mul(*s)?));
            match last {
                Some(last) if last < self.storage.numel => {}
                Some(last) => {
                    return Err(format!("the view reaches value {last} of a storage of {}", self.storage.numel))
                }
                None => return Err(format!("the view reaches past a storage of {}", self.storage.numel)),
            }
        }
        let mut out = Vec::with_capacity(count * w);
        let contiguous = {
            let mut expect = 1;
            self.shape.iter().zip(&self.stride).rev().all(|(&d, &s)| {
                let ok = d == 1 || s == expect;
                expect *= d;
                ok
            })
        };
        if contiguous {
            out.extend_from_slice(&bytes[self.offset * w..(self.offset + count) * w]);
        } else {
            let mut index = vec![0usize; self.shape.len()];
            for _ in 0..count {
                let at = self.offset + index.iter().zip(&self.stride).map(|(i, s)| i * s).sum::<usize>();
                out.extend_from_slice(&bytes[at * w..(at + 1) * w]);
                for d in (0..index.len()).rev() {
                    index[d] += 1;
                    if index[d] < self.shape[d] {
                        break;
                    }
                    index[d] = 0;
                }
            }
        }
        Tensor::from_raw_buffer(&out, self.storage.dtype, &self.shape, &Device::Cpu).map_err(|e| e.to_string())
    }
}

/// What the pickle's root holds: its tensors by name, its layout, its settings.
struct Found {
    layout: String,
    tensors: Vec<(String, TensorRef)>,
    settings: Vec<String>,
}

/// The tensors of the pickle's root: a state dict, a whole module or a dict of modules.
fn find_tensors(root: &Value) -> Result<Found, String> {
    let mut tensors = Vec::new();
    if let Some(class) = module_class(root) {
        walk_module(root, "", &mut tensors, 0)?;
        return Ok(Found { layout: format!("a whole module ({class})"), tensors, settings: Vec::new() });
    }
    let Some(entries) = root.entries() else {
        return Err(format!("holds {}, not a module, a dict of modules or a state dict", root.describe()));
    };
    let (mut modules, mut settings) = (Vec::new(), Vec::new());
    for (k, v) in &entries {
        let key = k.as_str().ok_or_else(|| format!("a dict key that is not a string: {}", k.describe()))?;
        if let Some(t) = tensor_of(v) {
            tensors.push((key.to_string(), t.map_err(|e| format!("{key}: {e}"))?));
        } else if module_class(v).is_some() {
            walk_module(v, &format!("{key}."), &mut tensors, 0)?;
            modules.push(key.to_string());
        } else if !matches!(v, Value::None) {
            settings.push(key.to_string());
        }
    }
    if tensors.is_empty() {
        let keys: Vec<String> = entries.iter().filter_map(|(k, _)| k.as_str().map(str::to_string)).take(8).collect();
        return Err(format!("holds a dict with no tensor or module (keys: {})", keys.join(", ")));
    }
    let layout = if modules.is_empty() {
        "a state dict".to_string()
    } else {
        format!("a dict of modules ({})", modules.join(", "))
    };
    Ok(Found { layout, tensors, settings })
}

/// The class of a pickled `torch.nn.Module` (an object whose state holds `_parameters` and
/// `_modules`).
fn module_class(v: &Value) -> Option<Global> {
    let Value::Object(o) = v else { return None };
    let o = o.borrow();
    let state = o.state.as_ref()?;
    (state.get("_parameters").is_some() && state.get("_modules").is_some()).then(|| o.class.clone())
}

/// Modules nested deeper than this are refused (a cycle, or not a model).
const MAX_DEPTH: usize = 64;

/// Collects the parameters and persistent buffers of the module `v` and of its submodules,
/// named by attribute path under `prefix`, as its `state_dict()` names them.
fn walk_module(v: &Value, prefix: &str, out: &mut Vec<(String, TensorRef)>, depth: usize) -> Result<(), String> {
    if depth > MAX_DEPTH {
        return Err(format!("{prefix}: modules nested more than {MAX_DEPTH} deep"));
    }
    let Value::Object(o) = v else { unreachable!("a module is an object") };
    let state = o.borrow().state.clone().expect("a module has a state");
    let dict = |key: &str| -> Result<Vec<(Value, Value)>, String> {
        match state.get(key) {
            None | Some(Value::None) => Ok(Vec::new()),
            Some(d) => d.entries().ok_or_else(|| format!("{prefix}{key}: {}, not a dict", d.describe())),
        }
    };
    let non_persistent: Vec<String> = state
        .get("_non_persistent_buffers_set")
        .map(|s| set_items(&s).iter().filter_map(|v| v.as_str().map(str::to_string)).collect())
        .unwrap_or_default();
    let none = Vec::new();
    for (table, skip) in [("_parameters", &none), ("_buffers", &non_persistent)] {
        for (k, t) in dict(table)? {
            let name = k.as_str().ok_or_else(|| format!("{prefix}{table}: a key that is not a string"))?;
            if matches!(t, Value::None) || skip.iter().any(|s| s == name) {
                continue;
            }
            let full = format!("{prefix}{name}");
            match tensor_of(&t) {
                Some(Ok(r)) => out.push((full, r)),
                Some(Err(e)) => return Err(format!("{full}: {e}")),
                None => return Err(format!("{full}: {}, not a tensor", t.describe())),
            }
        }
    }
    for (k, m) in dict("_modules")? {
        let name = k.as_str().ok_or_else(|| format!("{prefix}_modules: a key that is not a string"))?;
        if matches!(m, Value::None) {
            continue;
        }
        if module_class(&m).is_none() {
            return Err(format!("{prefix}{name}: {}, not a module", m.describe()));
        }
        walk_module(&m, &format!("{prefix}{name}."), out, depth + 1)?;
    }
    Ok(())
}

/// The items of a pickled set: `builtins.set([...])` or the list `EMPTY_SET` + `ADDITEMS` build.
fn set_items(v: &Value) -> Vec<Value> {
    match v {
        Value::Object(o) => o.borrow().args.items().and_then(|a| a.first().and_then(|l| l.items())).unwrap_or_default(),
        other => other.items().unwrap_or_default(),
    }
}

/// The tensor a value rebuilds (`torch._utils._rebuild_tensor_v2`, `_rebuild_parameter`,
/// `torch._tensor._rebuild_from_type_v2`); `None` if it is not a tensor, an error if it is one
/// of a kind that is not read (quantized, sparse, on the meta device, ...).
fn tensor_of(v: &Value) -> Option<Result<TensorRef, String>> {
    let Value::Object(o) = v else { return None };
    let o = o.borrow();
    rebuilt(&o.class, &o.args, 0)
}

fn rebuilt(class: &Global, args: &Value, depth: usize) -> Option<Result<TensorRef, String>> {
    let is_torch = class.module == "torch._utils" || class.module == "torch._tensor";
    if !is_torch || !class.name.starts_with("_rebuild") || depth > 4 {
        return None;
    }
    let args = args.items().unwrap_or_default();
    Some(match class.name.as_str() {
        "_rebuild_tensor_v2" | "_rebuild_tensor" => strided(&args),
        "_rebuild_parameter" | "_rebuild_parameter_with_state" => match args.first().map(tensor_of) {
            Some(Some(t)) => t,
            _ => Err("a parameter whose data is not a tensor".into()),
        },
        "_rebuild_from_type_v2" | "_rebuild_from_type" => match (args.first(), args.get(2)) {
            (Some(Value::Global(f)), Some(inner)) => {
                rebuilt(f, inner, depth + 1).unwrap_or_else(|| Err(format!("a tensor rebuilt by {f}")))
            }
            _ => Err("a tensor subclass without its rebuild function".into()),
        },
        other => Err(format!("a tensor rebuilt by {}.{other}, which is not read", class.module)),
    })
}

/// `_rebuild_tensor_v2(storage, storage_offset, size, stride, ...)`.
fn strided(args: &[Value]) -> Result<TensorRef, String> {
    let usizes = |v: Option<&Value>, what: &str| -> Result<Vec<usize>, String> {
        v.and_then(|v| v.items())
            .and_then(|items| items.iter().map(|i| i.as_int().and_then(|i| usize::try_from(i).ok())).collect())
            .ok_or_else(|| format!("a tensor whose {what} is not a tuple of sizes"))
    };
    let storage = storage_of(args.first().ok_or("a tensor without its storage")?)?;
    let offset = args.get(1).and_then(Value::as_int).and_then(|i| usize::try_from(i).ok()).ok_or("a bad offset")?;
    let shape = usizes(args.get(2), "size")?;
    let stride = usizes(args.get(3), "stride")?;
    if shape.len() != stride.len() {
        return Err(format!("a tensor of size {shape:?} with strides {stride:?}"));
    }
    Ok(TensorRef { storage, offset, shape, stride })
}

/// The persistent id `('storage', torch.FloatStorage, key, location, numel)`; the location
/// (`cpu`, `cuda:0`) is not used: every tensor loads on the CPU.
fn storage_of(v: &Value) -> Result<StorageRef, String> {
    let Value::Persistent(id) = v else { return Err(format!("a tensor whose storage is {}", v.describe())) };
    let items = id.items().unwrap_or_default();
    let (Some("storage"), Some(Value::Global(class)), Some(key), Some(numel)) =
        (items.first().and_then(Value::as_str), items.get(1), items.get(2).and_then(Value::as_str), items.get(4))
    else {
        return Err(format!(
            "a storage reference {} that is not ('storage', type, key, location, numel)",
            id.describe()
        ));
    };
    let (dtype, width) = match class.name.as_str() {
        "FloatStorage" => (DType::F32, 4),
        "DoubleStorage" => (DType::F64, 8),
        "HalfStorage" => (DType::F16, 2),
        "BFloat16Storage" => (DType::BF16, 2),
        "LongStorage" => (DType::I64, 8),
        "IntStorage" => (DType::I32, 4),
        "ShortStorage" => (DType::I16, 2),
        "ByteStorage" | "BoolStorage" => (DType::U8, 1),
        other => return Err(format!("storage type {}.{other} is not read", class.module)),
    };
    let numel = numel.as_int().and_then(|n| usize::try_from(n).ok()).ok_or("a storage of a bad size")?;
    Ok(StorageRef { key: key.to_string(), dtype, width, numel })
}

fn list(names: &[&str]) -> String {
    if names.is_empty() {
        "none".into()
    } else {
        names.join(", ")
    }
}
