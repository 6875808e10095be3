//! ONNX Runtime inference of exported modules, through `ort` with a dynamically loaded library.
//!
//! [`init`] loads the library once per process (from `ORT_DYLIB_PATH`, else the path the build
//! baked in) and creates the one `ort` environment. A [`ModuleSession`] runs one module's ONNX
//! graph; a [`StackSession`] runs every module of a model folder. Sessions use all graph
//! optimisations, the given number of intra-op threads and sequential execution (no inter-op
//! parallelism). `run` takes `&mut self` (as `ort` does): keep one session per worker.
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorElementType, TensorRef, ValueType};

use crate::artifact;
use crate::error::{Error, Result};

/// The process's `ort` environment, or why it could not be created.
static ENVIRONMENT: OnceLock<std::result::Result<Environment, String>> = OnceLock::new();

/// The ONNX Runtime library [`init`] loads: `ORT_DYLIB_PATH` if set and non-empty, else the
/// path baked in at build time.
pub fn library_path() -> PathBuf {
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => PathBuf::from(env!("PRR_ORT_DYLIB_DEFAULT")),
    }
}

fn environment() -> Result<&'static Environment> {
    ENVIRONMENT
        .get_or_init(|| {
            let path = library_path();
            let builder = ort::init_from(&path)
                .map_err(|e| format!("cannot load the ONNX Runtime library {}: {e}", path.display()))?;
            builder
                .with_name("prr")
                .with_telemetry(false)
                .build()
                .map_err(|e| format!("cannot create the ONNX Runtime environment (library {}): {e}", path.display()))
        })
        .as_ref()
        .map_err(|e| Error::Runtime(e.clone()))
}

/// Loads ONNX Runtime and creates the environment, once per process; later calls return the
/// first outcome. Session constructors call it themselves.
pub fn init() -> Result<()> {
    environment().map(|_| ())
}

fn rt(e: impl std::fmt::Display) -> Error {
    Error::Runtime(e.to_string())
}

/// The width of a float `[batch, width]` session input or output.
fn matrix_width(what: &str, name: &str, dtype: &ValueType) -> Result<usize> {
    match dtype {
        ValueType::Tensor { ty: TensorElementType::Float32, shape, .. } if shape.len() == 2 && shape[1] > 0 => {
            Ok(shape[1] as usize)
        }
        other => Err(Error::Runtime(format!("{what} `{name}` is {other:?}, not a float [batch, width] matrix"))),
    }
}

/// One module's ONNX graph in an ONNX Runtime session.
#[derive(Debug)]
pub struct ModuleSession {
    session: Session,
    input: usize,
    output: usize,
}

impl ModuleSession {
    /// Builds a session from an ONNX file.
    pub fn from_file(path: &Path, intra_threads: usize) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, intra_threads).map_err(|e| match e {
            Error::Runtime(r) => Error::Runtime(format!("{}: {r}", path.display())),
            e => e,
        })
    }

    /// Builds a session from ONNX model bytes (e.g. from [`crate::onnx::module_to_onnx`]).
    pub fn from_bytes(bytes: &[u8], intra_threads: usize) -> Result<Self> {
        let env = environment()?;
        let session = Session::builder(env)
            .map_err(rt)?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(rt)?
            .with_intra_threads(intra_threads)
            .map_err(rt)?
            .with_parallel_execution(false)
            .map_err(rt)?
            .with_inter_threads(1)
            .map_err(rt)?
            .commit_from_memory(bytes)
            .map_err(rt)?;
        let (input, output) = match (session.inputs(), session.outputs()) {
            ([i], [o]) => (matrix_width("input", i.name(), i.dtype())?, matrix_width("output", o.name(), o.dtype())?),
            (i, o) => {
                return Err(Error::Runtime(format!(
                    "the model has {} inputs and {} outputs (a module has one of each)",
                    i.len(),
                    o.len()
                )));
            }
        };
        Ok(ModuleSession { session, input, output })
    }

    /// Runs `batch` observations (row-major `[batch][input]`), returning `[batch][output]`.
    pub fn run(&mut self, obs: &[f32], batch: usize) -> Result<Vec<f32>> {
        if obs.len() != batch * self.input {
            return Err(Error::InvalidInput {
                field: "obs".into(),
                reason: format!("{} numbers for a batch of {batch} observations of {}", obs.len(), self.input),
            });
        }
        if batch == 0 {
            return Ok(Vec::new());
        }
        let input = TensorRef::from_array_view(([batch, self.input], obs)).map_err(rt)?;
        let outputs = self.session.run(ort::inputs![input]).map_err(rt)?;
        let (shape, data) = outputs[0].try_extract_tensor::<f32>().map_err(rt)?;
        if **shape != [batch as i64, self.output as i64] {
            return Err(Error::Runtime(format!(
                "the module returned shape {:?}, expected [{batch}, {}]",
                &**shape, self.output
            )));
        }
        Ok(data.to_vec())
    }

    /// Input width.
    pub fn input_size(&self) -> usize {
        self.input
    }

    /// Output width.
    pub fn output_size(&self) -> usize {
        self.output
    }
}

/// Sessions for every module of a model, in module order.
#[derive(Debug)]
pub struct StackSession {
    /// One session per module, in the stack's module order.
    pub modules: Vec<ModuleSession>,
}

impl StackSession {
    /// Builds sessions from a model folder read by [`artifact::read`]: from the very bytes that
    /// were hashed and checked there (nothing is read again), with the sessions' shapes checked
    /// against the model.
    pub fn from_folder(folder: &artifact::Folder, intra_threads: usize) -> Result<Self> {
        let model = &folder.model;
        if folder.modules.len() != model.stack.modules.len() {
            return Err(Error::Runtime(format!(
                "{} module files for the {} modules of `{}` version {}",
                folder.modules.len(),
                model.stack.modules.len(),
                model.name,
                model.version
            )));
        }
        let mut modules = Vec::with_capacity(folder.modules.len());
        for (file, module) in folder.modules.iter().zip(&model.stack.modules) {
            let path = &file.path;
            let session = ModuleSession::from_bytes(&file.bytes, intra_threads).map_err(|e| match e {
                Error::Runtime(r) => Error::artifact(path, format!("ONNX Runtime cannot load it: {r}")),
                e => e,
            })?;
            if session.input != model.stack.observation_size || session.output != module.mlp.output_size() {
                return Err(Error::artifact(
                    path,
                    format!(
                        "the session maps {} inputs to {} outputs, the model's module {} maps {} to {}",
                        session.input,
                        session.output,
                        module.id,
                        model.stack.observation_size,
                        module.mlp.output_size()
                    ),
                ));
            }
            modules.push(session);
        }
        Ok(StackSession { modules })
    }

    /// Reads the model folder `dir` once ([`artifact::read`], default limits) and builds its
    /// sessions from the bytes read.
    pub fn load(dir: &Path, intra_threads: usize) -> Result<Self> {
        Self::from_folder(&artifact::read(dir, &artifact::ReadLimits::default())?, intra_threads)
    }

    /// Every module's output for `batch` observations (row-major), in module order.
    pub fn run(&mut self, obs: &[f32], batch: usize) -> Result<Vec<Vec<f32>>> {
        self.modules.iter_mut().map(|m| m.run(obs, batch)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mlp::Activation;
    use crate::onnx::module_to_onnx;
    use crate::onnx::tests::random_mlp;

    fn assert_close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() < 1e-5, "element {i}: {x} vs {y}");
        }
    }

    fn observations(batch: usize, width: usize) -> Vec<f32> {
        (0..batch * width).map(|i| ((i * 7919 % 1000) as f32 / 500.0 - 1.0) * 1.5).collect()
    }

    #[test]
    fn onnx_runtime_matches_forward() {
        for activation in [Activation::Tanh, Activation::Relu] {
            let mlp = random_mlp(3, &[27, 64, 64, 4], activation);
            let mut session = ModuleSession::from_bytes(&module_to_onnx(&mlp, "L0"), 1).unwrap();
            assert_eq!((session.input_size(), session.output_size()), (27, 4));
            for batch in [1, 37] {
                let obs = observations(batch, 27);
                let got = session.run(&obs, batch).unwrap();
                assert_close(&got, &mlp.forward_vec(&obs, batch));
            }
            assert!(session.run(&[], 0).unwrap().is_empty());
        }
    }

    #[test]
    fn onnx_runtime_rejects_bad_input_and_models() {
        init().unwrap();
        let mlp = random_mlp(4, &[5, 3], Activation::Tanh);
        let mut session = ModuleSession::from_bytes(&module_to_onnx(&mlp, "x"), 1).unwrap();
        assert!(matches!(session.run(&[0.0; 9], 2), Err(Error::InvalidInput { .. })));
        assert!(matches!(ModuleSession::from_bytes(b"not onnx", 1), Err(Error::Runtime(_))));
        let missing = Path::new("/nonexistent/prr/L0.onnx");
        assert!(matches!(ModuleSession::from_file(missing, 1), Err(Error::Io { .. })));
    }

    #[test]
    fn stack_session_matches_module_outputs() {
        let root = tempfile::tempdir().unwrap();
        for continuous in [false, true] {
            let model = artifact::tests::sample_model(if continuous { "c" } else { "d" }, 1, continuous);
            let dir = artifact::save(&model, root.path()).unwrap();
            let folder = artifact::read(&dir, &artifact::ReadLimits::default()).unwrap();
            let model = folder.model.clone();
            let mut sessions = StackSession::from_folder(&folder, 1).unwrap();
            assert_eq!(sessions.modules.len(), 3);
            assert_eq!(StackSession::load(&dir, 1).unwrap().modules.len(), 3);
            // The sessions are built from the bytes read, not from the files again.
            let mut wrong = folder.clone();
            wrong.modules[0].bytes = b"not onnx".to_vec();
            assert!(
                matches!(StackSession::from_folder(&wrong, 1), Err(Error::Artifact { path, .. }) if path == dir.join("L0.onnx"))
            );
            wrong.modules.pop();
            assert!(StackSession::from_folder(&wrong, 1).is_err());
            let from_file = ModuleSession::from_file(&dir.join("L1.2.onnx"), 1).unwrap();
            assert_eq!(from_file.input_size(), 27);
            for batch in [1, 37] {
                let obs = observations(batch, 27);
                let got = sessions.run(&obs, batch).unwrap();
                let want = model.stack.module_outputs(&obs, batch);
                assert_eq!(got.len(), want.len());
                for (g, w) in got.iter().zip(&want) {
                    assert_close(g, w);
                }
            }
        }
    }
}
