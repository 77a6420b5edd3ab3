//! Rewrites the `metadata_props` of a serialized ONNX `ModelProto` without an ONNX library: the tests take
//! a valid fixture graph and give it lying or hostile `lmsc.*` metadata.
//!
//! `metadata_props` is field 14 of `ModelProto`, a repeated `StringStringEntryProto {key = 1; value = 2}`;
//! every other top-level field is copied through untouched.
#![allow(dead_code)]

const METADATA_FIELD: u64 = 14;

fn varint(bytes: &[u8], at: &mut usize) -> u64 {
    let mut v = 0u64;
    let mut shift = 0;
    loop {
        let b = bytes[*at];
        *at += 1;
        v |= ((b & 0x7f) as u64) << shift;
        if b & 0x80 == 0 {
            return v;
        }
        shift += 7;
    }
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn put_bytes(out: &mut Vec<u8>, field: u64, bytes: &[u8]) {
    put_varint(out, (field << 3) | 2);
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// The model without its metadata, and the metadata entries in file order.
pub fn split(model: &[u8]) -> (Vec<u8>, Vec<(String, String)>) {
    let mut rest = Vec::with_capacity(model.len());
    let mut meta = Vec::new();
    let mut at = 0;
    while at < model.len() {
        let start = at;
        let tag = varint(model, &mut at);
        match tag & 7 {
            0 => {
                varint(model, &mut at);
            }
            1 => at += 8,
            5 => at += 4,
            2 => {
                let len = varint(model, &mut at) as usize;
                let body = &model[at..at + len];
                at += len;
                if tag >> 3 == METADATA_FIELD {
                    meta.push(entry(body));
                    continue;
                }
            }
            w => panic!("unexpected wire type {w} in a ModelProto"),
        }
        rest.extend_from_slice(&model[start..at]);
    }
    (rest, meta)
}

fn entry(body: &[u8]) -> (String, String) {
    let (mut key, mut value) = (String::new(), String::new());
    let mut at = 0;
    while at < body.len() {
        let tag = varint(body, &mut at);
        let len = varint(body, &mut at) as usize;
        let s = String::from_utf8(body[at..at + len].to_vec()).unwrap();
        at += len;
        match tag >> 3 {
            1 => key = s,
            _ => value = s,
        }
    }
    (key, value)
}

/// `rest` (from [`split`]) with `meta` as its metadata.
pub fn join(rest: &[u8], meta: &[(String, String)]) -> Vec<u8> {
    let mut out = rest.to_vec();
    for (k, v) in meta {
        let mut e = Vec::new();
        put_bytes(&mut e, 1, k.as_bytes());
        put_bytes(&mut e, 2, v.as_bytes());
        put_bytes(&mut out, METADATA_FIELD, &e);
    }
    out
}

/// A copy of `model` with `key` set to `value` (added if missing), or removed when `value` is `None`.
pub fn with_key(model: &[u8], key: &str, value: Option<&str>) -> Vec<u8> {
    let (rest, mut meta) = split(model);
    meta.retain(|(k, _)| k != key);
    if let Some(v) = value {
        meta.push((key.to_string(), v.to_string()));
    }
    join(&rest, &meta)
}

/// The value of metadata `key`, if present.
pub fn key(model: &[u8], key: &str) -> Option<String> {
    split(model)
        .1
        .into_iter()
        .find(|(k, _)| k == key)
        .map(|(_, v)| v)
}
