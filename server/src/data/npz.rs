//! Writing and reading numpy `.npz` archives (the dataset and test-set files). Arrays are `.npy`
//! members of a deflate-compressed zip, written with fixed timestamps so the same content gives the
//! same bytes. `numpy.load(path)` reads them.

use std::fs::File;
use std::io::{Read, Write};
use std::path::Path;
use npyz::WriterBuilder;
use zip::write::SimpleFileOptions;

/// Errors of the npz reader and writer.
#[derive(Debug, thiserror::Error)]
pub enum NpzError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not a valid npz archive: {msg}")]
    Format { path: String, msg: String },
    #[error("{path}: array {name:?} is missing")]
    Missing { path: String, name: String },
    #[error("array {name:?}: shape {shape:?} needs {need} values, got {got}")]
    Shape { name: String, shape: Vec<u64>, need: usize, got: usize },
}

/// Element types the archives hold.
pub enum Array<'a> {
    F16(&'a [f32]),
    F32(&'a [f32]),
    F64(&'a [f64]),
    I64(&'a [i64]),
}

/// A `.npz` writer.
pub struct NpzWriter {
    zip: zip::ZipWriter<File>,
    path: String,
}

fn io(path: &str) -> impl Fn(std::io::Error) -> NpzError + '_ {
    move |source| NpzError::Io { path: path.to_string(), source }
}

impl NpzWriter {
    pub fn create(path: &Path) -> Result<Self, NpzError> {
        let p = path.display().to_string();
        let f = File::create(path).map_err(io(&p))?;
        Ok(Self { zip: zip::ZipWriter::new(f), path: p })
    }

    /// Add an array of the given shape (C order).
    pub fn add(&mut self, name: &str, shape: &[u64], data: Array<'_>) -> Result<(), NpzError> {
        let need = shape.iter().product::<u64>() as usize;
        let got = match &data {
            Array::F16(d) | Array::F32(d) => d.len(),
            Array::F64(d) => d.len(),
            Array::I64(d) => d.len(),
        };
        if need != got {
            return Err(NpzError::Shape { name: name.into(), shape: shape.to_vec(), need, got });
        }
        let mut buf = Vec::new();
        {
            macro_rules! write_all {
                ($t:ty, $it:expr) => {{
                    let opts = npyz::WriteOptions::<$t>::new().default_dtype().shape(shape);
                    let mut w = opts.writer(&mut buf).begin_nd().map_err(io(&self.path))?;
                    w.extend($it).map_err(io(&self.path))?;
                    w.finish().map_err(io(&self.path))?;
                }};
            }
            match data {
                Array::F16(d) => write_all!(half::f16, d.iter().map(|&v| half::f16::from_f32(v))),
                Array::F32(d) => write_all!(f32, d.iter().copied()),
                Array::F64(d) => write_all!(f64, d.iter().copied()),
                Array::I64(d) => write_all!(i64, d.iter().copied()),
            }
        }
        let options = SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated)
            .last_modified_time(zip::DateTime::default());
        self.zip
            .start_file(format!("{name}.npy"), options)
            .map_err(|e| NpzError::Format { path: self.path.clone(), msg: e.to_string() })?;
        self.zip.write_all(&buf).map_err(io(&self.path))?;
        Ok(())
    }

    pub fn finish(self) -> Result<(), NpzError> {
        let path = self.path.clone();
        self.zip.finish().map_err(|e| NpzError::Format { path, msg: e.to_string() })?;
        Ok(())
    }
}

/// A `.npz` reader (whole arrays, converted to f64).
pub struct NpzReader {
    zip: zip::ZipArchive<File>,
    path: String,
}

impl NpzReader {
    pub fn open(path: &Path) -> Result<Self, NpzError> {
        let p = path.display().to_string();
        let f = File::open(path).map_err(io(&p))?;
        let zip = zip::ZipArchive::new(f).map_err(|e| NpzError::Format { path: p.clone(), msg: e.to_string() })?;
        Ok(Self { zip, path: p })
    }

    /// Names of the arrays.
    pub fn names(&self) -> Vec<String> {
        self.zip.file_names().filter_map(|n| n.strip_suffix(".npy")).map(str::to_string).collect()
    }

    /// Read an array as f64 with its shape.
    pub fn read(&mut self, name: &str) -> Result<(Vec<u64>, Vec<f64>), NpzError> {
        let fmt = |msg: String| NpzError::Format { path: self.path.clone(), msg };
        let mut file = self
            .zip
            .by_name(&format!("{name}.npy"))
            .map_err(|_| NpzError::Missing { path: self.path.clone(), name: name.into() })?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes).map_err(io(&self.path))?;
        drop(file);
        let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| fmt(e.to_string()))?;
        let shape = npy.shape().to_vec();
        let dtype = npy.dtype();
        let descr = match &dtype {
            npyz::DType::Plain(t) => t.to_string(),
            other => return Err(fmt(format!("array {name}: unsupported dtype {other:?}"))),
        };
        let data: Vec<f64> = match descr.trim_start_matches(['<', '|', '=']) {
            "f2" => npy.into_vec::<half::f16>().map_err(|e| fmt(e.to_string()))?.into_iter().map(f64::from).collect(),
            "f4" => npy.into_vec::<f32>().map_err(|e| fmt(e.to_string()))?.into_iter().map(f64::from).collect(),
            "f8" => npy.into_vec::<f64>().map_err(|e| fmt(e.to_string()))?,
            "i8" => npy.into_vec::<i64>().map_err(|e| fmt(e.to_string()))?.into_iter().map(|v| v as f64).collect(),
            other => return Err(fmt(format!("array {name}: unsupported dtype {other}"))),
        };
        Ok((shape, data))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_and_deterministic_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let write = |p: &Path| {
            let mut w = NpzWriter::create(p).unwrap();
            w.add("a", &[2, 3], Array::F16(&[0.0, 1.0, 2.0, 3.5, -4.0, 0.1])).unwrap();
            w.add("b", &[2], Array::I64(&[7, -1])).unwrap();
            w.add("c", &[1], Array::F64(&[0.123456789])).unwrap();
            assert!(w.add("d", &[3], Array::F32(&[1.0])).is_err());
            w.finish().unwrap();
        };
        let (p1, p2) = (dir.path().join("x.npz"), dir.path().join("y.npz"));
        write(&p1);
        write(&p2);
        assert_eq!(std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap());
        let mut r = NpzReader::open(&p1).unwrap();
        let (shape, a) = r.read("a").unwrap();
        assert_eq!(shape, vec![2, 3]);
        assert!((a[5] - 0.1).abs() < 1e-3 && a[3] == 3.5);
        assert_eq!(r.read("b").unwrap().1, vec![7.0, -1.0]);
        assert_eq!(r.read("c").unwrap().1, vec![0.123456789]);
        assert!(matches!(r.read("zz"), Err(NpzError::Missing { .. })));
    }
}
