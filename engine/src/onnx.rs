//! ONNX export and import of one module's MLP.
//!
//! A module becomes a self-contained ONNX model (IR version 8, default-domain opset 17, producer
//! `prr`): input `obs` of float shape `[batch, input]` (`batch` a symbolic dimension), output `out`
//! of float shape `[batch, output]`, and per layer a `Gemm` node (`transB = 1`) with initializers
//! `W{i}` of shape `[output, input]` (the [`Layer`] row-major layout) and `b{i}` of shape
//! `[output]`, with a `Tanh` or `Relu` node between consecutive layers. The activation is also
//! recorded in the metadata entry `prr.activation`, so that one-layer modules keep it too.
//!
//! [`module_from_onnx`] reads exactly that structure back and refuses anything else with a reason.
use std::collections::HashMap;

use prost::Message as _;

use crate::mlp::{Activation, Layer, Mlp};

mod input_norm;

/// The ONNX schema subset, generated from `proto/onnx/onnx.proto` by the build script.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod proto {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

use proto::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto, attribute_proto::AttributeType, tensor_proto::DataLocation,
    tensor_proto::DataType, tensor_shape_proto::Dimension, tensor_shape_proto::dimension, type_proto,
};

/// The ONNX IR version written and accepted.
pub const IR_VERSION: i64 = 8;
/// The default-domain opset version written and accepted.
pub const OPSET_VERSION: i64 = 17;
/// `ModelProto.producer_name`.
pub const PRODUCER: &str = "prr";
/// Name of the graph input.
pub const INPUT: &str = "obs";
/// Name of the graph output.
pub const OUTPUT: &str = "out";
/// The symbolic batch dimension of the input and the output.
pub const BATCH_DIM: &str = "batch";
/// Metadata key holding the activation (`tanh` or `relu`).
pub const ACTIVATION_KEY: &str = "prr.activation";

fn activation_name(a: Activation) -> &'static str {
    match a {
        Activation::Tanh => "tanh",
        Activation::Relu => "relu",
    }
}

fn activation_op(a: Activation) -> &'static str {
    match a {
        Activation::Tanh => "Tanh",
        Activation::Relu => "Relu",
    }
}

fn float_value_info(name: &str, width: usize) -> ValueInfoProto {
    let dims = vec![
        Dimension { value: Some(dimension::Value::DimParam(BATCH_DIM.to_string())), ..Default::default() },
        Dimension { value: Some(dimension::Value::DimValue(width as i64)), ..Default::default() },
    ];
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(TensorShapeProto { dim: dims }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn float_tensor(name: String, dims: &[usize], data: &[f32]) -> TensorProto {
    let mut raw = Vec::with_capacity(data.len() * 4);
    for x in data {
        raw.extend_from_slice(&x.to_le_bytes());
    }
    TensorProto {
        name,
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: DataType::Float as i32,
        raw_data: raw,
        ..Default::default()
    }
}

/// Serialises `mlp` as an ONNX `ModelProto` whose graph is named `name` (see the module docs for
/// the exact structure).
///
/// # Panics
/// If `mlp` has no layers (a stack that passes [`crate::stack::Stack::validate`] has none such).
pub fn module_to_onnx(mlp: &Mlp, name: &str) -> Vec<u8> {
    assert!(!mlp.layers.is_empty(), "an MLP without layers has no ONNX form");
    let n = mlp.layers.len();
    let mut nodes = Vec::with_capacity(2 * n - 1);
    let mut initializers = Vec::with_capacity(2 * n);
    let mut prev = match &mlp.input_norm {
        Some(norm) => input_norm::write(norm, INPUT, &mut nodes, &mut initializers),
        None => INPUT.to_string(),
    };
    for (i, layer) in mlp.layers.iter().enumerate() {
        let (w, b) = (format!("W{i}"), format!("b{i}"));
        initializers.push(float_tensor(w.clone(), &[layer.output, layer.input], &layer.weight));
        initializers.push(float_tensor(b.clone(), &[layer.output], &layer.bias));
        let gemm_out = if i + 1 == n { OUTPUT.to_string() } else { format!("h{i}") };
        nodes.push(NodeProto {
            input: vec![prev, w, b],
            output: vec![gemm_out.clone()],
            name: format!("gemm{i}"),
            op_type: "Gemm".to_string(),
            attribute: vec![AttributeProto {
                name: "transB".to_string(),
                r#type: AttributeType::Int as i32,
                i: 1,
                ..Default::default()
            }],
            ..Default::default()
        });
        prev = gemm_out;
        if i + 1 < n {
            let act_out = format!("a{i}");
            nodes.push(NodeProto {
                input: vec![prev],
                output: vec![act_out.clone()],
                name: format!("act{i}"),
                op_type: activation_op(mlp.activation).to_string(),
                ..Default::default()
            });
            prev = act_out;
        }
    }
    let model = ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET_VERSION }],
        producer_name: PRODUCER.to_string(),
        producer_version: env!("CARGO_PKG_VERSION").to_string(),
        graph: Some(GraphProto {
            node: nodes,
            name: name.to_string(),
            initializer: initializers,
            input: vec![float_value_info(INPUT, mlp.input_size())],
            output: vec![float_value_info(OUTPUT, mlp.output_size())],
            ..Default::default()
        }),
        metadata_props: vec![StringStringEntryProto {
            key: ACTIVATION_KEY.to_string(),
            value: activation_name(mlp.activation).to_string(),
        }],
        ..Default::default()
    };
    model.encode_to_vec()
}

/// Parses a model written by [`module_to_onnx`] back into its [`Mlp`]. Anything with another
/// structure (other operators, attributes, types, shapes, opsets, dangling or unused tensors, ...)
/// is refused; the error says why.
pub fn module_from_onnx(bytes: &[u8]) -> Result<Mlp, String> {
    let model = ModelProto::decode(bytes).map_err(|e| format!("not an ONNX model (protobuf decoding failed: {e})"))?;
    check_versions(&model)?;
    let graph = model.graph.as_ref().ok_or("the model has no graph")?;
    if !graph.sparse_initializer.is_empty() {
        return Err("sparse initializers are not supported".into());
    }
    let io = graph_io(graph)?;
    let tensors = initializers(graph, &io)?;
    let metadata_activation = metadata_activation(&model)?;
    let prefix = input_norm::read(&graph.node, io.input, io.input_width, &tensors)?;
    let (layers, node_activation) = read_layers(graph, &io, &tensors, prefix.is_some())?;
    let activation = match (node_activation, metadata_activation) {
        (Some(a), Some(m)) if a != m => {
            return Err(format!(
                "the graph uses {} but metadata `{ACTIVATION_KEY}` says {}",
                activation_op(a),
                activation_name(m)
            ));
        }
        (Some(a), _) | (None, Some(a)) => a,
        (None, None) => Activation::default(),
    };
    Ok(Mlp { layers, activation, input_norm: prefix.map(|(norm, _)| norm) })
}

/// The IR version and the one default-domain opset import.
fn check_versions(model: &ModelProto) -> Result<(), String> {
    if model.ir_version != IR_VERSION {
        return Err(format!("IR version {} (expected {IR_VERSION})", model.ir_version));
    }
    match model.opset_import.as_slice() {
        [op] if is_default_domain(&op.domain) && op.version == OPSET_VERSION => Ok(()),
        ops => {
            let list: Vec<String> = ops.iter().map(|o| format!("`{}` {}", o.domain, o.version)).collect();
            Err(format!(
                "opset imports [{}] (expected only the default domain at version {OPSET_VERSION})",
                list.join(", ")
            ))
        }
    }
}

/// The graph's one input and one output.
struct GraphIo<'a> {
    input: &'a str,
    input_width: usize,
    output: &'a str,
    output_width: usize,
}

/// The graph's input `obs` and output `out`, float `[batch, width]` matrices of the same batch.
fn graph_io(graph: &GraphProto) -> Result<GraphIo<'_>, String> {
    let (input, input_width, batch) = match graph.input.as_slice() {
        [vi] => {
            let (width, batch) = batch_matrix(vi)?;
            (vi.name.as_str(), width, batch)
        }
        v => return Err(format!("the graph has {} inputs (expected 1)", v.len())),
    };
    let (output, output_width, out_batch) = match graph.output.as_slice() {
        [vi] => {
            let (width, batch) = batch_matrix(vi)?;
            (vi.name.as_str(), width, batch)
        }
        v => return Err(format!("the graph has {} outputs (expected 1)", v.len())),
    };
    if batch != out_batch {
        return Err(format!("input batch dimension `{batch}` and output batch dimension `{out_batch}` differ"));
    }
    if input != INPUT || output != OUTPUT {
        return Err(format!("graph input/output are `{input}`/`{output}` (expected `{INPUT}`/`{OUTPUT}`)"));
    }
    Ok(GraphIo { input, input_width, output, output_width })
}

/// The initializers by name, each named once and unlike the graph's input and output.
fn initializers<'a>(graph: &'a GraphProto, io: &GraphIo<'_>) -> Result<HashMap<&'a str, &'a TensorProto>, String> {
    let mut tensors: HashMap<&str, &TensorProto> = HashMap::new();
    for t in &graph.initializer {
        if t.name.is_empty() {
            return Err("an initializer has no name".into());
        }
        if t.name == io.input || t.name == io.output || tensors.insert(t.name.as_str(), t).is_some() {
            return Err(format!("initializer name `{}` is used twice", t.name));
        }
    }
    Ok(tensors)
}

/// The activation recorded in the metadata, if any.
fn metadata_activation(model: &ModelProto) -> Result<Option<Activation>, String> {
    match model.metadata_props.iter().find(|p| p.key == ACTIVATION_KEY) {
        None => Ok(None),
        Some(p) => match p.value.as_str() {
            "tanh" => Ok(Some(Activation::Tanh)),
            "relu" => Ok(Some(Activation::Relu)),
            other => Err(format!("unknown activation `{other}` in metadata `{ACTIVATION_KEY}`")),
        },
    }
}

/// Where the walk over the nodes is: the value the next node must read, its width, the names
/// written so far.
struct Walk<'a> {
    prev: String,
    width: usize,
    seen: Vec<&'a str>,
}

impl<'a> Walk<'a> {
    /// Moves on to the value `produced` by node `k` (`what` names it in errors).
    fn advance(&mut self, k: usize, what: &str, produced: &'a str, taken: bool) -> Result<(), String> {
        if taken || self.seen.contains(&produced) {
            return Err(format!("node {k} ({what}) writes `{produced}`, a name already in use"));
        }
        self.seen.push(produced);
        self.prev = produced.to_string();
        Ok(())
    }
}

/// The chain `Gemm (activation Gemm)*` from the input (or, when `normalised`, from the end of
/// the input normalisation that [`input_norm::read`] checked) to the output: the layers and the
/// one activation between them (none for a single layer).
fn read_layers(
    graph: &GraphProto,
    io: &GraphIo<'_>,
    tensors: &HashMap<&str, &TensorProto>,
    normalised: bool,
) -> Result<(Vec<Layer>, Option<Activation>), String> {
    let mut layers: Vec<Layer> = Vec::new();
    let mut node_activation: Option<Activation> = None;
    let mut walk = Walk { prev: io.input.to_string(), width: io.input_width, seen: vec![io.input] };
    let skip = if normalised { input_norm::NODES } else { 0 };
    for n in &graph.node[..skip] {
        walk.seen.push(n.output[0].as_str());
        walk.prev = n.output[0].clone();
    }
    let extra_tensors = if normalised { input_norm::TENSORS } else { 0 };
    let mut nodes = graph.node.iter().enumerate().skip(skip);
    loop {
        let Some((k, gemm)) = nodes.next() else {
            return Err("the graph has no Gemm node".into());
        };
        let layer = read_gemm(k, gemm, &walk, tensors)?;
        walk.width = layer.output;
        layers.push(layer);
        let produced = gemm.output[0].as_str();
        walk.advance(k, "Gemm", produced, tensors.contains_key(produced))?;
        if walk.prev == io.output {
            break;
        }
        let Some((k, act)) = nodes.next() else {
            return Err(format!("the last node writes `{}`, not the graph output `{}`", walk.prev, io.output));
        };
        let kind = read_activation(k, act, &walk.prev)?;
        match node_activation {
            Some(a) if a != kind => return Err("the graph mixes Tanh and Relu activations".into()),
            _ => node_activation = Some(kind),
        }
        let produced = act.output[0].as_str();
        walk.advance(k, &act.op_type, produced, produced == io.output || tensors.contains_key(produced))?;
    }
    if let Some((k, n)) = nodes.next() {
        return Err(format!("node {k} (`{}`) comes after the node that writes the graph output", n.op_type));
    }
    if 2 * layers.len() + extra_tensors != tensors.len() {
        let used = 2 * layers.len() + extra_tensors;
        return Err(format!("the graph has {} initializers, its nodes use {used}", tensors.len()));
    }
    if walk.width != io.output_width {
        return Err(format!(
            "the last Gemm outputs {} numbers, the graph output is declared with {}",
            walk.width, io.output_width
        ));
    }
    Ok((layers, node_activation))
}

/// Gemm node `k`, which must read `walk.prev`: its layer.
fn read_gemm(
    k: usize,
    gemm: &NodeProto,
    walk: &Walk<'_>,
    tensors: &HashMap<&str, &TensorProto>,
) -> Result<Layer, String> {
    check_node(k, gemm, "Gemm", 3)?;
    if gemm.input[0] != walk.prev {
        return Err(format!("node {k} (Gemm) reads `{}` (expected `{}`)", gemm.input[0], walk.prev));
    }
    check_gemm_attributes(k, &gemm.attribute)?;
    let w = tensors
        .get(gemm.input[1].as_str())
        .ok_or_else(|| format!("node {k} (Gemm) takes weight `{}`, which is not an initializer", gemm.input[1]))?;
    let b = tensors
        .get(gemm.input[2].as_str())
        .ok_or_else(|| format!("node {k} (Gemm) takes bias `{}`, which is not an initializer", gemm.input[2]))?;
    if gemm.input[1] == gemm.input[2] {
        return Err(format!("node {k} (Gemm) uses `{}` as weight and bias", gemm.input[1]));
    }
    let (w_dims, weight) = float_data(w)?;
    let (b_dims, bias) = float_data(b)?;
    let width = walk.width;
    let out = match w_dims.as_slice() {
        [o, i] if *i == width && *o > 0 => *o,
        d => {
            return Err(format!("weight `{}` has shape {d:?} (expected [output, {width}] with output > 0)", w.name));
        }
    };
    if b_dims != [out] {
        return Err(format!("bias `{}` has shape {b_dims:?} (expected [{out}])", b.name));
    }
    Ok(Layer { input: width, output: out, weight, bias })
}

/// Activation node `k`, which must read `prev`: its kind.
fn read_activation(k: usize, act: &NodeProto, prev: &str) -> Result<Activation, String> {
    let kind = match act.op_type.as_str() {
        "Tanh" => Activation::Tanh,
        "Relu" => Activation::Relu,
        other => return Err(format!("node {k} is `{other}` (expected Tanh or Relu after a Gemm)")),
    };
    check_node(k, act, &act.op_type, 1)?;
    if !act.attribute.is_empty() {
        return Err(format!("node {k} ({}) has attributes", act.op_type));
    }
    if act.input[0] != prev {
        return Err(format!("node {k} ({}) reads `{}` (expected `{prev}`)", act.op_type, act.input[0]));
    }
    Ok(kind)
}

fn is_default_domain(domain: &str) -> bool {
    domain.is_empty() || domain == "ai.onnx"
}

/// Checks a node's operator, domain and arity.
fn check_node(k: usize, node: &NodeProto, op: &str, inputs: usize) -> Result<(), String> {
    if node.op_type != op {
        return Err(format!("node {k} is `{}` (expected {op})", node.op_type));
    }
    if !is_default_domain(&node.domain) {
        return Err(format!("node {k} ({op}) is from domain `{}`", node.domain));
    }
    if node.input.len() != inputs || node.output.len() != 1 {
        return Err(format!(
            "node {k} ({op}) has {} inputs and {} outputs (expected {inputs} and 1)",
            node.input.len(),
            node.output.len()
        ));
    }
    Ok(())
}

/// `transB` must be 1; `alpha`, `beta` and `transA` may only be present with their defaults.
fn check_gemm_attributes(k: usize, attrs: &[AttributeProto]) -> Result<(), String> {
    let mut trans_b = false;
    for a in attrs {
        let is = |t: AttributeType| a.r#type == t as i32;
        let ok = match a.name.as_str() {
            "transB" if is(AttributeType::Int) && a.i == 1 => {
                trans_b = true;
                true
            }
            "transA" => is(AttributeType::Int) && a.i == 0,
            "alpha" | "beta" => is(AttributeType::Float) && a.f == 1.0,
            _ => false,
        };
        if !ok {
            return Err(format!("node {k} (Gemm) has unsupported attribute `{}`", a.name));
        }
    }
    if !trans_b {
        return Err(format!("node {k} (Gemm) lacks transB = 1"));
    }
    Ok(())
}

/// A float tensor's shape and contents (from `raw_data` or `float_data`).
fn float_data(t: &TensorProto) -> Result<(Vec<usize>, Vec<f32>), String> {
    if t.data_type != DataType::Float as i32 {
        return Err(format!("tensor `{}` has data type {} (expected float)", t.name, t.data_type));
    }
    if t.data_location != DataLocation::Default as i32 || !t.external_data.is_empty() {
        return Err(format!("tensor `{}` stores its data externally", t.name));
    }
    if !(t.int32_data.is_empty()
        && t.int64_data.is_empty()
        && t.string_data.is_empty()
        && t.double_data.is_empty()
        && t.uint64_data.is_empty())
    {
        return Err(format!("tensor `{}` holds non-float data", t.name));
    }
    let dims: Vec<usize> = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("tensor `{}` has negative dimension {d}", t.name)))
        .collect::<Result<_, _>>()?;
    let count = dims
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| format!("tensor `{}` is too large", t.name))?;
    let data = if t.raw_data.is_empty() {
        t.float_data.clone()
    } else {
        if !t.float_data.is_empty() {
            return Err(format!("tensor `{}` has both raw_data and float_data", t.name));
        }
        if !t.raw_data.len().is_multiple_of(4) {
            return Err(format!(
                "tensor `{}` has {} raw bytes, not a whole number of floats",
                t.name,
                t.raw_data.len()
            ));
        }
        t.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    };
    if data.len() != count {
        return Err(format!("tensor `{}` of shape {dims:?} holds {} numbers (expected {count})", t.name, data.len()));
    }
    Ok((dims, data))
}

/// A float `[symbol, width]` value: returns `(width, symbol)`.
fn batch_matrix(vi: &ValueInfoProto) -> Result<(usize, String), String> {
    let tensor = match vi.r#type.as_ref().and_then(|t| t.value.as_ref()) {
        Some(type_proto::Value::TensorType(t)) => t,
        None => return Err(format!("graph value `{}` is not a tensor", vi.name)),
    };
    if tensor.elem_type != DataType::Float as i32 {
        return Err(format!("graph value `{}` has element type {} (expected float)", vi.name, tensor.elem_type));
    }
    let dims = tensor.shape.as_ref().map(|s| s.dim.as_slice()).unwrap_or_default();
    match dims {
        [
            Dimension { value: Some(dimension::Value::DimParam(batch)), .. },
            Dimension { value: Some(dimension::Value::DimValue(w)), .. },
        ] if !batch.is_empty() && *w > 0 => Ok((*w as usize, batch.clone())),
        _ => Err(format!("graph value `{}` is not a float [batch, width] matrix with a symbolic batch", vi.name)),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::env::Rng;
    use rand::{Rng as _, SeedableRng};

    pub(crate) fn random_mlp(seed: u64, sizes: &[usize], activation: Activation) -> Mlp {
        let mut rng = Rng::seed_from_u64(seed);
        let mut mlp = Mlp::orthogonal(sizes, 0.01, activation, &mut rng);
        for l in &mut mlp.layers {
            l.bias.iter_mut().for_each(|b| *b = rng.random_range(-0.5..0.5));
        }
        mlp
    }

    #[test]
    fn onnx_round_trip_is_exact() {
        for activation in [Activation::Tanh, Activation::Relu] {
            let mlp = random_mlp(7, &[27, 64, 64, 4], activation);
            assert!(mlp.layers.iter().all(|l| l.bias.iter().all(|b| *b != 0.0)));
            let bytes = module_to_onnx(&mlp, "L0");
            assert_eq!(module_from_onnx(&bytes).unwrap(), mlp);
        }
        // One layer: the activation survives through the metadata.
        let single = random_mlp(8, &[3, 2], Activation::Relu);
        assert_eq!(module_from_onnx(&module_to_onnx(&single, "x")).unwrap(), single);
    }

    pub(crate) fn normalised_mlp(seed: u64, sizes: &[usize]) -> Mlp {
        let mut mlp = random_mlp(seed, sizes, Activation::Tanh);
        let n = sizes[0];
        let mean = (0..n).map(|i| i as f32 * 0.3 - 0.7).collect();
        let std = (0..n).map(|i| 0.5 + i as f32 * 0.25).collect();
        mlp.input_norm = Some(crate::mlp::InputNorm { mean, std, clip: 10.0 });
        mlp
    }

    #[test]
    fn onnx_round_trip_keeps_the_input_normalisation() {
        let mlp = normalised_mlp(3, &[3, 16, 1]);
        let bytes = module_to_onnx(&mlp, "L0");
        assert_eq!(module_from_onnx(&bytes).unwrap(), mlp);
        let g = ModelProto::decode(bytes.as_slice()).unwrap().graph.unwrap();
        let ops: Vec<&str> = g.node.iter().map(|n| n.op_type.as_str()).collect();
        assert_eq!(ops, ["Sub", "Div", "Clip", "Gemm", "Tanh", "Gemm"]);
        let refused = |f: &dyn Fn(&mut GraphProto), want: &str| {
            let err = edit(&mlp, |m| f(m.graph.as_mut().unwrap())).unwrap_err();
            assert!(err.contains(want), "{err} (wanted {want})");
        };
        refused(&|g| g.node[0].input[0] = "x".into(), "reads `x`");
        refused(&|g| g.node[1].input[0] = "obs".into(), "reads `obs`");
        refused(&|g| g.initializer[1].raw_data[..4].copy_from_slice(&0f32.to_le_bytes()), "not positive");
        refused(&|g| g.initializer[2].raw_data.copy_from_slice(&(-5f32).to_le_bytes()), "not to [-c, c]");
        refused(&|g| g.initializer[0].dims = vec![1, 3], "shape");
        refused(&|g| g.node[2].op_type = "Relu".into(), "expected Clip");
        refused(&|g| g.node.truncate(2), "ends inside");
        refused(&|g| g.node[3].input[0] = "obs".into(), "reads `obs`");
    }

    #[test]
    fn onnx_header_is_as_documented() {
        let mlp = random_mlp(1, &[5, 8, 3], Activation::Tanh);
        let model = ModelProto::decode(module_to_onnx(&mlp, "L1.2").as_slice()).unwrap();
        assert_eq!(model.ir_version, 8);
        assert_eq!(model.producer_name, "prr");
        assert_eq!(model.opset_import.len(), 1);
        assert_eq!((model.opset_import[0].domain.as_str(), model.opset_import[0].version), ("", 17));
        let g = model.graph.unwrap();
        assert_eq!(g.name, "L1.2");
        let ops: Vec<&str> = g.node.iter().map(|n| n.op_type.as_str()).collect();
        assert_eq!(ops, ["Gemm", "Tanh", "Gemm"]);
        assert_eq!(g.initializer[0].dims, [8, 5]);
        assert_eq!(g.initializer[1].dims, [8]);
        assert_eq!(batch_matrix(&g.input[0]).unwrap(), (5, "batch".to_string()));
        assert_eq!(batch_matrix(&g.output[0]).unwrap(), (3, "batch".to_string()));
    }

    fn edit(mlp: &Mlp, f: impl FnOnce(&mut ModelProto)) -> Result<Mlp, String> {
        let mut model = ModelProto::decode(module_to_onnx(mlp, "m").as_slice()).unwrap();
        f(&mut model);
        module_from_onnx(&model.encode_to_vec())
    }

    #[test]
    fn onnx_import_rejects_other_structures() {
        let mlp = random_mlp(2, &[4, 6, 2], Activation::Tanh);
        type Edit = Box<dyn FnOnce(&mut ModelProto)>;
        fn gr(f: impl FnOnce(&mut GraphProto) + 'static) -> Edit {
            Box::new(move |m: &mut ModelProto| f(m.graph.as_mut().unwrap()))
        }
        let cases: Vec<(&str, Edit)> = vec![
            ("IR version", Box::new(|m| m.ir_version = 7)),
            ("opset", Box::new(|m| m.opset_import[0].version = 13)),
            ("no graph", Box::new(|m| m.graph = None)),
            ("metadata", Box::new(|m| m.metadata_props[0].value = "relu".into())),
            ("expected Tanh or Relu", gr(|g| g.node[1].op_type = "Sigmoid".into())),
            ("transB", gr(|g| g.node[0].attribute.clear())),
            ("unsupported attribute", gr(|g| g.node[2].attribute[0].name = "x".into())),
            ("shape", gr(|g| g.initializer[0].dims = vec![6, 3])),
            ("holds", gr(|g| g.initializer[1].raw_data.truncate(8))),
            ("data type", gr(|g| g.initializer[2].data_type = 11)),
            ("initializers", gr(|g| g.initializer.push(float_tensor("z".into(), &[1], &[0.0])))),
            ("reads", gr(|g| g.node[2].input[0] = "h0".into())),
            ("inputs", gr(|g| g.input.clear())),
            ("declared", gr(|g| g.output[0] = float_value_info(OUTPUT, 3))),
            ("domain", gr(|g| g.node[0].domain = "com.example".into())),
            ("after the node", gr(|g| g.node.push(g.node[1].clone()))),
        ];
        for (want, f) in cases {
            let err = edit(&mlp, f).unwrap_err();
            assert!(err.contains(want), "expected `{want}` in `{err}`");
        }
        assert!(module_from_onnx(b"\xff\xff\xff not protobuf").unwrap_err().contains("not an ONNX model"));
    }
}
