//! A minimal ONNX model writer (protobuf by hand), for fixtures and tests that need a real model
//! before, or without, training one: a tiny MLP, a model with the wrong input shape, and so on.
//!
//! It covers what such fixtures need: float tensors, initializers, nodes with int and float
//! attributes, fixed or symbolic dimensions. Trained networks come from the trainer's exporter.

/// ONNX `TensorProto.DataType.FLOAT`.
const FLOAT: i64 = 1;
/// The IR version written: ONNX Runtime 1.31 reads up to 13.
pub const IR_VERSION: i64 = 8;
/// The default-domain operator set written.
pub const OPSET: i64 = 13;

/// One dimension of a graph input or output.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Dim {
    Fixed(i64),
    Symbolic(String),
}

/// A node attribute.
#[derive(Debug, Clone, PartialEq)]
pub enum Attr {
    Int(i64),
    Float(f32),
    Ints(Vec<i64>),
}

#[derive(Debug, Clone)]
struct Node {
    op: String,
    inputs: Vec<String>,
    outputs: Vec<String>,
    attrs: Vec<(String, Attr)>,
}

#[derive(Debug, Clone)]
struct Initializer {
    name: String,
    dims: Vec<i64>,
    data: Vec<f32>,
}

/// Builds a single-graph float32 ONNX model.
#[derive(Debug, Clone, Default)]
pub struct GraphBuilder {
    name: String,
    inputs: Vec<(String, Vec<Dim>)>,
    outputs: Vec<(String, Vec<Dim>)>,
    initializers: Vec<Initializer>,
    nodes: Vec<Node>,
    doc: String,
}

impl GraphBuilder {
    pub fn new(name: &str) -> Self {
        Self {
            name: name.to_owned(),
            ..Self::default()
        }
    }

    /// Free text stored as the model's `doc_string`.
    pub fn doc(mut self, doc: &str) -> Self {
        doc.clone_into(&mut self.doc);
        self
    }

    pub fn input(mut self, name: &str, dims: &[Dim]) -> Self {
        self.inputs.push((name.to_owned(), dims.to_vec()));
        self
    }

    pub fn output(mut self, name: &str, dims: &[Dim]) -> Self {
        self.outputs.push((name.to_owned(), dims.to_vec()));
        self
    }

    /// A constant float tensor; `data.len()` must equal the product of `dims`.
    pub fn initializer(mut self, name: &str, dims: &[i64], data: Vec<f32>) -> Self {
        self.initializers.push(Initializer {
            name: name.to_owned(),
            dims: dims.to_vec(),
            data,
        });
        self
    }

    pub fn node(
        mut self,
        op: &str,
        inputs: &[&str],
        outputs: &[&str],
        attrs: &[(&str, Attr)],
    ) -> Self {
        self.nodes.push(Node {
            op: op.to_owned(),
            inputs: inputs.iter().map(|s| (*s).to_owned()).collect(),
            outputs: outputs.iter().map(|s| (*s).to_owned()).collect(),
            attrs: attrs
                .iter()
                .map(|(n, a)| ((*n).to_owned(), a.clone()))
                .collect(),
        });
        self
    }

    /// The serialized `ModelProto`.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut graph = Vec::new();
        for (i, node) in self.nodes.iter().enumerate() {
            put_message(&mut graph, 1, &encode_node(node, i));
        }
        put_string(&mut graph, 2, &self.name);
        for init in &self.initializers {
            put_message(&mut graph, 5, &encode_tensor(init));
        }
        for (name, dims) in &self.inputs {
            put_message(&mut graph, 11, &encode_value_info(name, dims));
        }
        for (name, dims) in &self.outputs {
            put_message(&mut graph, 12, &encode_value_info(name, dims));
        }

        let mut model = Vec::new();
        put_varint_field(&mut model, 1, IR_VERSION as u64);
        put_string(&mut model, 2, "mvsa");
        put_string(&mut model, 3, env!("CARGO_PKG_VERSION"));
        if !self.doc.is_empty() {
            put_string(&mut model, 6, &self.doc);
        }
        put_message(&mut model, 7, &graph);
        let mut opset = Vec::new();
        put_string(&mut opset, 1, "");
        put_varint_field(&mut opset, 2, OPSET as u64);
        put_message(&mut model, 8, &opset);
        model
    }
}

fn encode_node(node: &Node, index: usize) -> Vec<u8> {
    let mut out = Vec::new();
    for input in &node.inputs {
        put_string(&mut out, 1, input);
    }
    for output in &node.outputs {
        put_string(&mut out, 2, output);
    }
    put_string(&mut out, 3, &format!("{}_{index}", node.op));
    put_string(&mut out, 4, &node.op);
    for (name, attr) in &node.attrs {
        let mut a = Vec::new();
        put_string(&mut a, 1, name);
        // AttributeProto.type: FLOAT = 1, INT = 2, INTS = 7.
        match attr {
            Attr::Float(f) => {
                put_key(&mut a, 2, 5);
                a.extend_from_slice(&f.to_le_bytes());
                put_varint_field(&mut a, 20, 1);
            }
            Attr::Int(i) => {
                put_varint_field(&mut a, 3, *i as u64);
                put_varint_field(&mut a, 20, 2);
            }
            Attr::Ints(ints) => {
                for i in ints {
                    put_varint_field(&mut a, 8, *i as u64);
                }
                put_varint_field(&mut a, 20, 7);
            }
        }
        put_message(&mut out, 5, &a);
    }
    out
}

fn encode_tensor(init: &Initializer) -> Vec<u8> {
    let mut out = Vec::new();
    for d in &init.dims {
        put_varint_field(&mut out, 1, *d as u64);
    }
    put_varint_field(&mut out, 2, FLOAT as u64);
    put_string(&mut out, 8, &init.name);
    let raw: Vec<u8> = init.data.iter().flat_map(|v| v.to_le_bytes()).collect();
    put_bytes(&mut out, 9, &raw);
    out
}

fn encode_value_info(name: &str, dims: &[Dim]) -> Vec<u8> {
    let mut shape = Vec::new();
    for dim in dims {
        let mut d = Vec::new();
        match dim {
            Dim::Fixed(v) => put_varint_field(&mut d, 1, *v as u64),
            Dim::Symbolic(s) => put_string(&mut d, 2, s),
        }
        put_message(&mut shape, 1, &d);
    }
    let mut tensor_type = Vec::new();
    put_varint_field(&mut tensor_type, 1, FLOAT as u64);
    put_message(&mut tensor_type, 2, &shape);
    let mut type_proto = Vec::new();
    put_message(&mut type_proto, 1, &tensor_type);
    let mut out = Vec::new();
    put_string(&mut out, 1, name);
    put_message(&mut out, 2, &type_proto);
    out
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn put_key(out: &mut Vec<u8>, field: u32, wire_type: u8) {
    put_varint(out, (u64::from(field) << 3) | u64::from(wire_type));
}

fn put_varint_field(out: &mut Vec<u8>, field: u32, v: u64) {
    put_key(out, field, 0);
    put_varint(out, v);
}

fn put_bytes(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    put_key(out, field, 2);
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

fn put_string(out: &mut Vec<u8>, field: u32, s: &str) {
    put_bytes(out, field, s.as_bytes());
}

fn put_message(out: &mut Vec<u8>, field: u32, message: &[u8]) {
    put_bytes(out, field, message);
}

/// `y = relu(x · w + b)` with `x: [batch, inputs]`: the smallest model with learned-looking
/// weights, used by the runtime smoke test and by fixtures.
pub fn tiny_mlp(inputs: usize, outputs: usize, weights: &[f32], bias: &[f32]) -> GraphBuilder {
    let batch = Dim::Symbolic("batch".into());
    GraphBuilder::new("tiny_mlp")
        .doc("mvsa test fixture")
        .input("x", &[batch.clone(), Dim::Fixed(inputs as i64)])
        .output("y", &[batch, Dim::Fixed(outputs as i64)])
        .initializer("w", &[inputs as i64, outputs as i64], weights.to_vec())
        .initializer("b", &[outputs as i64], bias.to_vec())
        .node("MatMul", &["x", "w"], &["xw"], &[])
        .node("Add", &["xw", "b"], &["pre"], &[])
        .node("Relu", &["pre"], &["y"], &[])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varints_match_protobuf() {
        let mut v = Vec::new();
        put_varint(&mut v, 300);
        assert_eq!(v, [0xAC, 0x02]);
        let mut v = Vec::new();
        put_varint_field(&mut v, 20, 2);
        assert_eq!(v, [0xA0, 0x01, 0x02]);
    }
}
