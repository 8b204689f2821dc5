//! Typed reading and writing of safetensors files with errors that name the
//! file and the tensor. Float tensors that hold a NaN or an infinity are
//! refused when read: a model with one bad weight must not load.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use crate::error::{file_err, Result};

/// A tensor to write: name, dtype, shape and little-endian bytes.
pub struct Out {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

impl Out {
    pub fn f32(name: impl Into<String>, shape: Vec<usize>, v: &[f32]) -> Self {
        Self::new(
            name,
            Dtype::F32,
            shape,
            v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        )
    }
    pub fn f64(name: impl Into<String>, shape: Vec<usize>, v: &[f64]) -> Self {
        Self::new(
            name,
            Dtype::F64,
            shape,
            v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        )
    }
    pub fn i32(name: impl Into<String>, shape: Vec<usize>, v: &[i32]) -> Self {
        Self::new(
            name,
            Dtype::I32,
            shape,
            v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        )
    }
    pub fn f16(name: impl Into<String>, shape: Vec<usize>, v: &[half::f16]) -> Self {
        Self::new(
            name,
            Dtype::F16,
            shape,
            v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        )
    }
    fn new(name: impl Into<String>, dtype: Dtype, shape: Vec<usize>, bytes: Vec<u8>) -> Self {
        Self {
            name: name.into(),
            dtype,
            shape,
            bytes,
        }
    }
}

/// Safetensors bytes of `tensors` with `metadata`.
pub fn serialize(tensors: &[Out], metadata: HashMap<String, String>, path: &Path) -> Result<Vec<u8>> {
    let views = tensors
        .iter()
        .map(|t| {
            TensorView::new(t.dtype, t.shape.clone(), &t.bytes)
                .map(|v| (t.name.clone(), v))
                .map_err(|e| file_err(path, format!("tensor `{}`: {e}", t.name)))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize(views, Some(metadata)).map_err(|e| file_err(path, e))
}

/// Reads tensors from one parsed file.
pub struct Reader<'a> {
    pub st: SafeTensors<'a>,
    pub path: &'a Path,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8], path: &'a Path) -> Result<Self> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| file_err(path, e))?;
        Ok(Self { st, path })
    }

    pub fn has(&self, name: &str) -> bool {
        self.st.tensor(name).is_ok()
    }

    fn view(&self, name: &str, dtype: Dtype) -> Result<TensorView<'a>> {
        let v = self
            .st
            .tensor(name)
            .map_err(|_| file_err(self.path, format!("tensor `{name}` is missing")))?;
        if v.dtype() != dtype {
            return Err(file_err(
                self.path,
                format!("tensor `{name}`: expected dtype {dtype:?}, found {:?}", v.dtype()),
            ));
        }
        Ok(v)
    }

    /// Shape and values of an f32 tensor of rank `rank`.
    pub fn f32(&self, name: &str, rank: usize) -> Result<(Vec<usize>, Vec<f32>)> {
        let v = self.view(name, Dtype::F32)?;
        self.rank(name, &v, rank)?;
        let vals: Vec<f32> = v
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        finite(self.path, name, &vals, |x: &f32| x.is_finite())?;
        Ok((v.shape().to_vec(), vals))
    }

    /// Shape and values of an f32 tensor of whatever rank it has.
    pub fn f32_any_rank(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        let rank = self.view(name, Dtype::F32)?.shape().len();
        self.f32(name, rank)
    }

    pub fn i32(&self, name: &str, rank: usize) -> Result<(Vec<usize>, Vec<i32>)> {
        let v = self.view(name, Dtype::I32)?;
        self.rank(name, &v, rank)?;
        let vals = v
            .data()
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok((v.shape().to_vec(), vals))
    }

    pub fn f16(&self, name: &str, rank: usize) -> Result<(Vec<usize>, Vec<half::f16>)> {
        let v = self.view(name, Dtype::F16)?;
        self.rank(name, &v, rank)?;
        let vals: Vec<half::f16> = v
            .data()
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]))
            .collect();
        finite(self.path, name, &vals, |x: &half::f16| x.is_finite())?;
        Ok((v.shape().to_vec(), vals))
    }

    /// Names of the tensors in the file, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut n: Vec<&str> = self.st.names();
        n.sort_unstable();
        n
    }

    fn rank(&self, name: &str, v: &TensorView, rank: usize) -> Result<()> {
        if v.shape().len() != rank {
            return Err(file_err(
                self.path,
                format!(
                    "tensor `{name}`: expected {rank} dimensions, found shape {:?}",
                    v.shape()
                ),
            ));
        }
        Ok(())
    }
}

/// Refuses a tensor holding a value that is not finite, naming it and the
/// first such position.
pub fn finite<T: std::fmt::Display>(path: &Path, name: &str, v: &[T], ok: impl Fn(&T) -> bool) -> Result<()> {
    match v.iter().position(|x| !ok(x)) {
        None => Ok(()),
        Some(i) => Err(file_err(
            path,
            format!(
                "tensor `{name}` holds {} at flat index {i} (not finite): refusing to load it",
                v[i]
            ),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_floats_are_refused_naming_the_tensor() {
        let path = Path::new("m.safetensors");
        let good = Out::f32("a.weight", vec![2], &[1.0, 2.0]);
        let bad = Out::f32("b.weight", vec![3], &[1.0, f32::NAN, 0.0]);
        let bytes = serialize(&[good, bad], HashMap::new(), path).unwrap();
        let r = Reader::new(&bytes, path).unwrap();
        assert_eq!(r.f32("a.weight", 1).unwrap().1, vec![1.0, 2.0]);
        let e = r.f32("b.weight", 1).unwrap_err().to_string();
        assert!(
            e.contains("m.safetensors") && e.contains("`b.weight`") && e.contains("NaN"),
            "{e}"
        );
        let e = r.f32("c.weight", 1).unwrap_err().to_string();
        assert!(e.contains("`c.weight` is missing"), "{e}");
    }
}
