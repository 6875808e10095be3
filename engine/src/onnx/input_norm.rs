//! A module's [`InputNorm`] in ONNX: three nodes in front of the first `Gemm`,
//! `Sub(obs, obs_mean) -> Div(., obs_std) -> Clip(., obs_clip_min, obs_clip_max)`, with
//! initializers `obs_mean` and `obs_std` of shape `[input]` and the scalar bounds `-clip` and
//! `clip`. In f32 these are exactly the engine's operations, so ONNX Runtime's normalised input
//! equals [`InputNorm::apply`]'s bit for bit.
use std::collections::HashMap;

use super::proto::{NodeProto, TensorProto};
use super::{check_node, float_data, float_tensor};
use crate::mlp::InputNorm;

/// Initializer names, in the order the nodes use them.
const MEAN: &str = "obs_mean";
const STD: &str = "obs_std";
const CLIP_MIN: &str = "obs_clip_min";
const CLIP_MAX: &str = "obs_clip_max";
/// How many initializers the normalisation adds.
pub(super) const TENSORS: usize = 4;
/// How many nodes it adds.
pub(super) const NODES: usize = 3;

fn node(op: &str, inputs: &[&str], output: &str) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.to_string()],
        name: format!("norm_{}", op.to_lowercase()),
        op_type: op.to_string(),
        ..Default::default()
    }
}

/// Appends the normalisation of graph input `input` to `nodes` and `initializers`; returns the
/// name of the normalised value the first layer reads.
pub(super) fn write(
    norm: &InputNorm,
    input: &str,
    nodes: &mut Vec<NodeProto>,
    initializers: &mut Vec<TensorProto>,
) -> String {
    let width = norm.mean.len();
    initializers.push(float_tensor(MEAN.into(), &[width], &norm.mean));
    initializers.push(float_tensor(STD.into(), &[width], &norm.std));
    initializers.push(float_tensor(CLIP_MIN.into(), &[], &[-norm.clip]));
    initializers.push(float_tensor(CLIP_MAX.into(), &[], &[norm.clip]));
    nodes.push(node("Sub", &[input, MEAN], "obs_centred"));
    nodes.push(node("Div", &["obs_centred", STD], "obs_scaled"));
    nodes.push(node("Clip", &["obs_scaled", CLIP_MIN, CLIP_MAX], "obs_norm"));
    "obs_norm".to_string()
}

/// The initializer node `k` takes as its input `i`, of shape `dims`.
fn constant(
    k: usize,
    n: &NodeProto,
    i: usize,
    dims: &[usize],
    tensors: &HashMap<&str, &TensorProto>,
) -> Result<Vec<f32>, String> {
    let name = n.input[i].as_str();
    let t = tensors
        .get(name)
        .ok_or_else(|| format!("node {k} ({}) takes `{name}`, which is not an initializer", n.op_type))?;
    let (d, data) = float_data(t)?;
    if d != dims {
        return Err(format!("tensor `{name}` has shape {d:?} (expected {dims:?})"));
    }
    Ok(data)
}

/// The normalisation at the start of `nodes` (which read graph input `input` of `width`
/// numbers), if the first node is a `Sub`: the normalisation and the value its last node writes.
/// A prefix of another structure is refused with the reason.
pub(super) fn read(
    nodes: &[NodeProto],
    input: &str,
    width: usize,
    tensors: &HashMap<&str, &TensorProto>,
) -> Result<Option<(InputNorm, String)>, String> {
    if nodes.first().is_none_or(|n| n.op_type != "Sub") {
        return Ok(None);
    }
    let [sub, div, clip] = match nodes {
        [a, b, c, ..] => [a, b, c],
        _ => return Err("the graph ends inside its input normalisation".into()),
    };
    check_node(0, sub, "Sub", 2)?;
    check_node(1, div, "Div", 2)?;
    check_node(2, clip, "Clip", 3)?;
    let chain = [(sub, input), (div, sub.output[0].as_str()), (clip, div.output[0].as_str())];
    for (k, (n, reads)) in chain.iter().enumerate() {
        if n.input[0] != *reads {
            return Err(format!("node {k} ({}) reads `{}` (expected `{reads}`)", n.op_type, n.input[0]));
        }
        if !n.attribute.is_empty() {
            return Err(format!("node {k} ({}) has attributes", n.op_type));
        }
        let out = n.output[0].as_str();
        if out == input || tensors.contains_key(out) || chain[..k].iter().any(|(p, _)| p.output[0] == out) {
            return Err(format!("node {k} ({}) writes `{out}`, a name already in use", n.op_type));
        }
    }
    let mean = constant(0, sub, 1, &[width], tensors)?;
    let std = constant(1, div, 1, &[width], tensors)?;
    let (lo, hi) = (constant(2, clip, 1, &[], tensors)?[0], constant(2, clip, 2, &[], tensors)?[0]);
    if lo != -hi {
        return Err(format!("the input normalisation clips to [{lo}, {hi}], not to [-c, c]"));
    }
    let mut names: Vec<&str> = [sub, div, clip].iter().map(|n| n.input[1].as_str()).collect();
    names.push(clip.input[2].as_str());
    names.sort_unstable();
    names.dedup();
    if names.len() != TENSORS {
        return Err("the input normalisation uses one initializer twice".into());
    }
    let norm = InputNorm { mean, std, clip: hi };
    norm.validate(width)?;
    Ok(Some((norm, clip.output[0].clone())))
}
