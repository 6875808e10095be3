//! Structure-aware request generation over protobuf descriptors, for the fuzz test of every RPC:
//! random messages of any type (hostile strings, non-finite numbers, unknown enum numbers, empty
//! and huge repeated fields, random `Struct`s), mutations of valid requests, merged encodings
//! (every field sent twice), corrupted encodings and raw bytes; and a gRPC codec of plain bytes,
//! so that any body can be sent to any method.
use prost::Message as _;
use prost::bytes::{Buf as _, BufMut as _, Bytes};
use prost_reflect::{
    DescriptorPool, DynamicMessage, FieldDescriptor, Kind, MapKey, MessageDescriptor, ReflectMessage as _, Value,
};
use rand::seq::IndexedRandom as _;
use rand::{Rng as _, SeedableRng as _};
use rand_chacha::ChaCha8Rng;
use tonic::Status;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};

/// Nesting depth past which no message field is set (`Struct` and `Value` nest without end).
const MAX_DEPTH: u32 = 6;

/// Strings no handler should trust: paths out of a folder, NUL bytes, 5,000-character names,
/// control and bidirectional characters, numbers that overflow, format directives.
pub fn hostile_strings() -> Vec<String> {
    let mut s: Vec<String> = [
        "",
        " ",
        ".",
        "..",
        "../x",
        "../../../../etc/passwd",
        "/etc/passwd",
        "a/../../b",
        "x\0y",
        "\0",
        "fetch-the-key\0",
        "key1\n",
        "\u{202e}key1",
        "\u{feff}",
        "😀",
        "CON",
        "%s%n%x",
        "-1",
        "NaN",
        "inf",
        "-inf",
        "1e309",
        "18446744073709551616",
        "0x10",
        " key1",
        "key1 ",
        ".tmp-1-1-1",
    ]
    .map(String::from)
    .to_vec();
    s.push("a".repeat(5000));
    s.push("é".repeat(5000));
    s.push("../".repeat(2000));
    // Backquotes around a long name: error messages cut what they quote between backquotes.
    s.push(format!("`{}`", "b".repeat(5000)));
    s.push("`".repeat(3000));
    s
}

/// The generator: a seeded random stream, a dictionary of names the daemon knows (so that some
/// requests reach deep into the handlers), and an element budget per message.
pub struct Gen {
    /// The random stream.
    pub rng: ChaCha8Rng,
    known: Vec<String>,
    hostile: Vec<String>,
    budget: usize,
}

/// Elements (list items, map entries) one generated message may hold in all.
const BUDGET: usize = 400_000;

impl Gen {
    /// A generator seeded with `seed`, drawing names from `known` and [`hostile_strings`].
    pub fn new(seed: u64, known: &[&str]) -> Gen {
        Gen {
            rng: ChaCha8Rng::seed_from_u64(seed),
            known: known.iter().map(|s| s.to_string()).collect(),
            hostile: hostile_strings(),
            budget: BUDGET,
        }
    }

    /// A random message of type `desc`.
    pub fn message(&mut self, desc: &MessageDescriptor) -> DynamicMessage {
        self.budget = BUDGET;
        self.message_at(desc, 0)
    }

    fn message_at(&mut self, desc: &MessageDescriptor, depth: u32) -> DynamicMessage {
        let mut m = DynamicMessage::new(desc.clone());
        for f in desc.fields() {
            // Deep messages get fewer fields, so that recursive types end.
            let p = if depth >= MAX_DEPTH { 0.0 } else { 0.65 / (1.0 + depth as f64 * 0.3) };
            if self.rng.random_bool(p) {
                let v = self.field_value(&f, depth);
                m.set_field(&f, v);
            }
        }
        m
    }

    /// A random value for field `f` as a whole: a list, a map or one value.
    pub fn field_value(&mut self, f: &FieldDescriptor, depth: u32) -> Value {
        if f.is_map() {
            let Kind::Message(entry) = f.kind() else { unreachable!("a map field is a message of entries") };
            let (kf, vf) = (entry.map_entry_key_field(), entry.map_entry_value_field());
            let n = self.length(false);
            let map = (0..n).map(|_| (self.map_key(&kf.kind()), self.single(&vf.kind(), depth + 1))).collect();
            Value::Map(map)
        } else if f.is_list() {
            let scalar = !matches!(f.kind(), Kind::Message(_) | Kind::String | Kind::Bytes);
            let n = self.length(scalar);
            Value::List((0..n).map(|_| self.single(&f.kind(), depth + 1)).collect())
        } else {
            self.single(&f.kind(), depth)
        }
    }

    /// A list length: often empty or short, sometimes an observation's length, sometimes huge
    /// (within the budget; numbers may pass the daemon's message limit).
    fn length(&mut self, scalar: bool) -> usize {
        let n = match self.rng.random_range(0..100) {
            0..25 => 0,
            25..70 => self.rng.random_range(1..=4),
            70..85 if scalar => *[26, 27, 28, 54, 27 * 100].choose(&mut self.rng).unwrap_or(&27),
            70..85 => self.rng.random_range(5..=20),
            _ if scalar => self.rng.random_range(1_000..=300_000),
            _ => self.rng.random_range(100..=2_000),
        };
        let n = n.min(self.budget);
        self.budget -= n;
        n
    }

    fn map_key(&mut self, kind: &Kind) -> MapKey {
        match self.single(kind, MAX_DEPTH) {
            Value::Bool(b) => MapKey::Bool(b),
            Value::I32(v) => MapKey::I32(v),
            Value::I64(v) => MapKey::I64(v),
            Value::U32(v) => MapKey::U32(v),
            Value::U64(v) => MapKey::U64(v),
            Value::String(s) => MapKey::String(s),
            _ => MapKey::String(String::new()),
        }
    }

    /// One value of `kind`.
    fn single(&mut self, kind: &Kind, depth: u32) -> Value {
        match kind {
            Kind::Double => Value::F64(self.f64()),
            Kind::Float => Value::F32(self.f32()),
            Kind::Int32 | Kind::Sint32 | Kind::Sfixed32 => Value::I32(self.i64() as i32),
            Kind::Int64 | Kind::Sint64 | Kind::Sfixed64 => Value::I64(self.i64()),
            Kind::Uint32 | Kind::Fixed32 => Value::U32(self.u64() as u32),
            Kind::Uint64 | Kind::Fixed64 => Value::U64(self.u64()),
            Kind::Bool => Value::Bool(self.rng.random()),
            Kind::String => Value::String(self.string()),
            Kind::Bytes => {
                let n = self.rng.random_range(0..64);
                Value::Bytes((0..n).map(|_| self.rng.random::<u8>()).collect::<Vec<u8>>().into())
            }
            Kind::Enum(e) => {
                let known: Vec<i32> = e.values().map(|v| v.number()).collect();
                let unknown = [-1, 99, i32::MAX, i32::MIN];
                let pool = if self.rng.random_bool(0.7) { &known[..] } else { &unknown[..] };
                Value::EnumNumber(*pool.choose(&mut self.rng).unwrap_or(&0))
            }
            Kind::Message(m) => Value::Message(self.message_at(m, depth + 1)),
        }
    }

    /// A known name (half the time), a hostile string, or random characters.
    pub fn string(&mut self) -> String {
        match self.rng.random_range(0..10) {
            0..5 => self.known.choose(&mut self.rng).cloned().unwrap_or_default(),
            5..9 => self.hostile.choose(&mut self.rng).cloned().unwrap_or_default(),
            _ => {
                let n = self.rng.random_range(1..40);
                (0..n).map(|_| char::from_u32(self.rng.random_range(0..0x3000)).unwrap_or('?')).collect()
            }
        }
    }

    fn f32(&mut self) -> f32 {
        let special =
            [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.0, -0.0, f32::MIN_POSITIVE / 4.0, f32::MAX, f32::MIN, 1e30];
        if self.rng.random_bool(0.3) {
            *special.choose(&mut self.rng).unwrap_or(&0.0)
        } else {
            self.rng.random_range(-2.0..2.0)
        }
    }

    fn f64(&mut self) -> f64 {
        let special =
            [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 0.0, -0.0, 5e-324, f64::MAX, -1.0, 1e30, 1e9, 4.0, 16.0, 0.5];
        if self.rng.random_bool(0.5) {
            *special.choose(&mut self.rng).unwrap_or(&0.0)
        } else {
            self.rng.random_range(-2.0..64.0)
        }
    }

    fn u64(&mut self) -> u64 {
        let special = [0, 1, 2, 3, 10, 100, 1 << 31, u32::MAX as u64, 1 << 53, 1_000_001, u64::MAX];
        if self.rng.random_bool(0.4) {
            *special.choose(&mut self.rng).unwrap_or(&0)
        } else {
            self.rng.random_range(0..1000)
        }
    }

    fn i64(&mut self) -> i64 {
        let special = [0, -1, 1, i32::MIN as i64, i32::MAX as i64, i64::MIN, i64::MAX];
        if self.rng.random_bool(0.4) {
            *special.choose(&mut self.rng).unwrap_or(&0)
        } else {
            self.rng.random_range(-100..1000)
        }
    }

    /// `msg` with one to three fields replaced by random values or cleared, at any depth.
    pub fn mutate(&mut self, msg: &mut DynamicMessage) {
        self.budget = BUDGET;
        for _ in 0..self.rng.random_range(1..=3) {
            self.mutate_one(msg, 0);
        }
    }

    fn mutate_one(&mut self, msg: &mut DynamicMessage, depth: u32) {
        let fields: Vec<FieldDescriptor> = msg.descriptor().fields().collect();
        let Some(f) = fields.choose(&mut self.rng).cloned() else { return };
        let nested = matches!(f.kind(), Kind::Message(_)) && !f.is_map() && msg.has_field(&f);
        if nested && depth < MAX_DEPTH && self.rng.random_bool(0.6) {
            match msg.get_field_mut(&f) {
                Value::Message(m) => return self.mutate_one(m, depth + 1),
                Value::List(items) if !items.is_empty() => {
                    let i = self.rng.random_range(0..items.len());
                    if let Value::Message(m) = &mut items[i] {
                        return self.mutate_one(m, depth + 1);
                    }
                }
                _ => {}
            }
        }
        if self.rng.random_bool(0.2) {
            msg.clear_field(&f);
        } else {
            let v = self.field_value(&f, depth);
            msg.set_field(&f, v);
        }
    }

    /// `bytes` damaged on the wire: truncated, bytes flipped or inserted, or a field appended
    /// whose length or wire type is impossible.
    pub fn corrupt(&mut self, bytes: &[u8]) -> Bytes {
        let mut b = bytes.to_vec();
        match self.rng.random_range(0..4) {
            0 if !b.is_empty() => b.truncate(self.rng.random_range(0..b.len())),
            1 if !b.is_empty() => {
                for _ in 0..self.rng.random_range(1..=4) {
                    let i = self.rng.random_range(0..b.len());
                    b[i] ^= 1 << self.rng.random_range(0..8);
                }
            }
            2 => {
                let i = self.rng.random_range(0..=b.len());
                b.insert(i, self.rng.random());
            }
            _ => {
                // Field 4, length-delimited, with a length far past the end; or a group start.
                let tail: &[&[u8]] = &[&[0x22, 0xff, 0xff, 0xff, 0xff, 0x0f], &[0x23], &[0x0c], &[0x80; 11]];
                b.extend_from_slice(tail.choose(&mut self.rng).copied().unwrap_or(&[0x23]));
            }
        }
        b.into()
    }

    /// Random bytes: usually short, sometimes a few kilobytes.
    pub fn random_bytes(&mut self) -> Bytes {
        let n = if self.rng.random_bool(0.8) { self.rng.random_range(0..64) } else { self.rng.random_range(64..8192) };
        (0..n).map(|_| self.rng.random::<u8>()).collect::<Vec<u8>>().into()
    }
}

/// The encoding of `first` followed by that of `second` (of one type): protobuf merges them, so
/// every scalar field set in both arrives twice, the last winning, and lists concatenate.
pub fn merged(first: &DynamicMessage, second: &DynamicMessage) -> Bytes {
    let mut b = first.encode_to_vec();
    b.extend(second.encode_to_vec());
    b.into()
}

/// Whether `bytes` decode as a message of type `desc` (what the server's prost decoder does).
pub fn decodes(desc: &MessageDescriptor, bytes: &[u8]) -> bool {
    DynamicMessage::decode(desc.clone(), bytes).is_ok()
}

/// The descriptors of everything the daemon may serve: `prr.v1`, gRPC health and reflection.
pub fn descriptor_pool() -> Result<DescriptorPool, prost_reflect::DescriptorError> {
    let mut pool = DescriptorPool::decode(prr_proto::FILE_DESCRIPTOR_SET)?;
    pool.decode_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)?;
    pool.decode_file_descriptor_set(tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET)?;
    pool.decode_file_descriptor_set(tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET)?;
    Ok(pool)
}

/// A gRPC codec of plain bytes both ways: the body sent is exactly the bytes given.
#[derive(Debug, Clone, Copy, Default)]
pub struct RawCodec;

impl Codec for RawCodec {
    type Encode = Bytes;
    type Decode = Bytes;
    type Encoder = RawCodec;
    type Decoder = RawCodec;

    fn encoder(&mut self) -> RawCodec {
        RawCodec
    }

    fn decoder(&mut self) -> RawCodec {
        RawCodec
    }
}

impl Encoder for RawCodec {
    type Item = Bytes;
    type Error = Status;

    fn encode(&mut self, item: Bytes, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        dst.put(item);
        Ok(())
    }
}

impl Decoder for RawCodec {
    type Item = Bytes;
    type Error = Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<Bytes>, Status> {
        Ok(Some(src.copy_to_bytes(src.remaining())))
    }
}
