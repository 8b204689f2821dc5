//! burn modules as safetensors with PyTorch names and layouts, so other tools
//! can read them: module paths joined by dots, Linear weights stored
//! `[out, in]` (burn keeps `[in, out]`), normalisation `gamma`/`beta` renamed
//! `weight`/`bias`, BatchNorm `running_mean`/`running_var` included. Any
//! module works (the detector, the language model). Loading refuses tensors
//! that are missing, misshapen or hold a NaN or an infinity, naming them.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::error::{file_err, Error, Result};

/// One exported tensor: PyTorch shape and row-major f32 values.
#[derive(Debug, Clone, PartialEq)]
pub struct Exported {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// Module-path stack shared by the collector and the loader.
#[derive(Default)]
struct Path_ {
    stack: Vec<(String, String)>,
}

impl Path_ {
    fn enter(&mut self, name: &str, container: &str) {
        self.stack.push((name.to_string(), container.to_string()));
    }

    fn exit(&mut self) {
        self.stack.pop();
    }

    /// (PyTorch name, whether the tensor is a Linear weight to transpose).
    fn current(&self) -> (String, bool) {
        let mut names: Vec<&str> = self.stack.iter().map(|(n, _)| n.as_str()).collect();
        let (leaf, parent) = self
            .stack
            .last()
            .map(|(n, c)| (n.as_str(), c.as_str()))
            .unwrap_or(("", ""));
        let is_norm = parent == "Struct:BatchNorm" || parent == "Struct:LayerNorm";
        if let Some(last) = names.last_mut() {
            match (is_norm, leaf) {
                (true, "gamma") => *last = "weight",
                (true, "beta") => *last = "bias",
                _ => {}
            }
        }
        // Linear-like modules keep burn's [in, out]; PyTorch stores [out, in].
        let linear = matches!(parent, "Struct:Linear" | "Struct:LoraLinear" | "Struct:LmHead");
        (names.join("."), linear && leaf == "weight")
    }
}

struct Collector {
    path: Path_,
    out: BTreeMap<String, Exported>,
}

impl ModuleVisitor for Collector {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.path.enter(name, container_type);
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.exit();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let (name, transpose) = self.path.current();
        let mut t = param.val();
        if transpose && D == 2 {
            t = t.transpose();
        }
        let data = t.into_data().convert::<f32>();
        let shape = data.shape().to_vec();
        let values = data.try_to_vec::<f32>().expect("converted to f32");
        self.out.insert(name, Exported { shape, values });
    }
}

/// Every tensor of the model under its PyTorch name.
pub fn export_tensors<M: Module>(model: &M) -> BTreeMap<String, Exported> {
    let mut c = Collector {
        path: Path_::default(),
        out: BTreeMap::new(),
    };
    model.visit(&mut c);
    c.out
}

/// Safetensors bytes of the model, with `metadata` (e.g. the config JSON).
pub fn to_safetensors<M: Module>(model: &M, metadata: HashMap<String, String>) -> Result<Vec<u8>> {
    tensors_to_safetensors(export_tensors(model), metadata)
}

/// Safetensors bytes of named f32 tensors.
pub fn tensors_to_safetensors(
    tensors: BTreeMap<String, Exported>,
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .into_iter()
        .map(|(n, e)| (n, e.shape, e.values.iter().flat_map(|v| v.to_le_bytes()).collect()))
        .collect();
    let views = bytes
        .iter()
        .map(|(n, s, b)| {
            Ok((
                n.clone(),
                TensorView::new(Dtype::F32, s.clone(), b).map_err(|e| Error::Invalid(e.to_string()))?,
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize(views, Some(metadata)).map_err(|e| Error::Invalid(e.to_string()))
}

struct Loader<'a> {
    path: Path_,
    files: &'a [SafeTensors<'a>],
    errors: Vec<String>,
    used: usize,
}

impl ModuleMapper for Loader<'_> {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.path.enter(name, container_type);
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.exit();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (name, transpose) = self.path.current();
        let view = match self.files.iter().find_map(|f| f.tensor(&name).ok()) {
            Some(v) => v,
            None => {
                self.errors.push(format!("tensor `{name}` is missing"));
                return param;
            }
        };
        let mut want: Vec<usize> = param.shape().dims::<D>().to_vec();
        if transpose {
            want.reverse();
        }
        if view.shape() != want.as_slice() {
            self.errors.push(format!(
                "tensor `{name}`: expected shape {want:?}, found {:?}",
                view.shape()
            ));
            return param;
        }
        let Some(values) = to_f32(&view) else {
            self.errors.push(format!(
                "tensor `{name}`: dtype {:?} is not f32, f16 or bf16",
                view.dtype()
            ));
            return param;
        };
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            self.errors.push(format!(
                "tensor `{name}` holds {} at flat index {i} (not finite): refusing to load it",
                values[i]
            ));
            return param;
        }
        self.used += 1;
        param.map(|t| {
            let loaded = Tensor::<D>::from_data(TensorData::new(values, want), &t.device());
            if transpose {
                loaded.transpose()
            } else {
                loaded
            }
        })
    }
}

/// Sets every float parameter's gradient tracking to `trainable(name)`, by
/// PyTorch name: freezes a model but for the parts being fine-tuned.
pub fn set_trainable<M: Module>(model: M, trainable: &dyn Fn(&str) -> bool) -> M {
    struct Freezer<'a> {
        path: Path_,
        trainable: &'a dyn Fn(&str) -> bool,
    }
    impl ModuleMapper for Freezer<'_> {
        fn enter_module(&mut self, name: &str, container_type: &str) {
            self.path.enter(name, container_type);
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.exit();
        }
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (name, _) = self.path.current();
            param.set_require_grad((self.trainable)(&name))
        }
    }
    model.map(&mut Freezer {
        path: Path_::default(),
        trainable,
    })
}

/// Row-major f32 values of an f32, f16 or bf16 tensor.
fn to_f32(view: &TensorView) -> Option<Vec<f32>> {
    let d = view.data();
    Some(match view.dtype() {
        Dtype::F32 => d
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::BF16 => d
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::F16 => d
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        _ => return None,
    })
}

/// Loads weights written by [`to_safetensors`] into `model` (same config).
pub fn load_safetensors<M: Module>(model: M, bytes: &[u8], path: &Path) -> Result<M> {
    let file = SafeTensors::deserialize(bytes).map_err(|e| file_err(path, e))?;
    load_from(model, &[file], path)
}

/// Loads every parameter of `model` from the tensors of `files` (the shards of
/// one checkpoint), by PyTorch name; every tensor in the files must be used.
/// Errors name `origin` and the first tensor that is missing, misshapen or
/// not finite.
pub fn load_from<M: Module>(model: M, files: &[SafeTensors], origin: &Path) -> Result<M> {
    let err = |message: String| file_err(origin, message);
    let mut loader = Loader {
        path: Path_::default(),
        files,
        errors: Vec::new(),
        used: 0,
    };
    let model = model.map(&mut loader);
    if let Some(first) = loader.errors.first() {
        return Err(err(format!("{first} ({} problems in all)", loader.errors.len())));
    }
    let in_files: usize = files.iter().map(|f| f.len()).sum();
    if loader.used != in_files {
        return Err(err(format!(
            "{in_files} tensors in the file, the model has {}",
            loader.used
        )));
    }
    Ok(model)
}
