//! The homed-pose JSON, byte for byte as `encode_pose` writes it with orjson: the key order of
//! the `HomedPose` model, compact, floats in their shortest round-trip form with orjson's
//! notation (ryu's digits; an exponent from 1e16 up and below 1e-5, signed: `1e+16`, `1e-7`),
//! non-finite floats as `null`.

use crate::rotations::{Mat3, Quat, Vec3};

/// Appends `value` as orjson writes a float.
pub fn write_float(out: &mut Vec<u8>, value: f64) {
    if !value.is_finite() {
        out.extend_from_slice(b"null");
        return;
    }
    let mut buffer = ryu::Buffer::new();
    let text = buffer.format_finite(value).as_bytes();
    match text.iter().position(|&b| b == b'e') {
        Some(at) if text.get(at + 1) != Some(&b'-') => {
            out.extend_from_slice(&text[..=at]);
            out.push(b'+');
            out.extend_from_slice(&text[at + 1..]);
        }
        _ => out.extend_from_slice(text),
    }
}

/// `value` as a JSON string, escaped as orjson escapes it (quote, backslash, control
/// characters; everything else as UTF-8).
pub fn json_string(value: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(value.len() + 2);
    out.push(b'"');
    for &b in value.as_bytes() {
        match b {
            b'"' => out.extend_from_slice(b"\\\""),
            b'\\' => out.extend_from_slice(b"\\\\"),
            b'\x08' => out.extend_from_slice(b"\\b"),
            b'\t' => out.extend_from_slice(b"\\t"),
            b'\n' => out.extend_from_slice(b"\\n"),
            b'\x0c' => out.extend_from_slice(b"\\f"),
            b'\r' => out.extend_from_slice(b"\\r"),
            0..=0x1f => out.extend_from_slice(format!("\\u{b:04x}").as_bytes()),
            _ => out.push(b),
        }
    }
    out.push(b'"');
    out
}

fn write_bool(out: &mut Vec<u8>, value: bool) {
    out.extend_from_slice(if value { b"true" } else { b"false" });
}

fn write_floats(out: &mut Vec<u8>, values: &[f64]) {
    out.push(b'[');
    for (i, &v) in values.iter().enumerate() {
        if i > 0 {
            out.push(b',');
        }
        write_float(out, v);
    }
    out.push(b']');
}

/// The fields of one homed pose that are not the tracker's flags.
pub struct PoseFields<'a> {
    pub tracker_json: &'a [u8],
    pub seq: u64,
    pub stamp: f64,
    pub position: &'a Vec3,
    pub orientation: &'a Quat,
    pub rotmat: &'a Mat3,
    pub zyx_deg: &'a Vec3,
}

/// The tracker's flags copied into every pose.
pub struct Flags {
    pub home_done: bool,
    pub zero_done: bool,
    pub teach_point_order: u8,
    pub waiting_for_avg: bool,
    pub frame_valid: bool,
}

/// The `homed` JSON of one output pose (orientation as x, y, z, w).
pub fn encode_pose(pose: &PoseFields, flags: &Flags) -> Vec<u8> {
    let mut out = Vec::with_capacity(448);
    out.extend_from_slice(b"{\"tracker\":");
    out.extend_from_slice(pose.tracker_json);
    out.extend_from_slice(b",\"seq\":");
    out.extend_from_slice(itoa(pose.seq).as_bytes());
    out.extend_from_slice(b",\"stamp\":");
    write_float(&mut out, pose.stamp);
    out.extend_from_slice(if flags.home_done {
        b",\"frame\":\"homed\"".as_slice()
    } else {
        b",\"frame\":\"raw\"".as_slice()
    });
    let [x, y, z] = *pose.position;
    out.extend_from_slice(b",\"position\":{\"x\":");
    write_float(&mut out, x);
    out.extend_from_slice(b",\"y\":");
    write_float(&mut out, y);
    out.extend_from_slice(b",\"z\":");
    write_float(&mut out, z);
    let [qw, qx, qy, qz] = *pose.orientation;
    out.extend_from_slice(b"},\"orientation\":{\"x\":");
    write_float(&mut out, qx);
    out.extend_from_slice(b",\"y\":");
    write_float(&mut out, qy);
    out.extend_from_slice(b",\"z\":");
    write_float(&mut out, qz);
    out.extend_from_slice(b",\"w\":");
    write_float(&mut out, qw);
    out.extend_from_slice(b"},\"rotmat\":[");
    for (i, row) in pose.rotmat.iter().enumerate() {
        if i > 0 {
            out.push(b',');
        }
        write_floats(&mut out, row);
    }
    out.extend_from_slice(b"],\"zyx_deg\":");
    write_floats(&mut out, pose.zyx_deg);
    out.extend_from_slice(b",\"home_done\":");
    write_bool(&mut out, flags.home_done);
    out.extend_from_slice(b",\"zero_done\":");
    write_bool(&mut out, flags.zero_done);
    out.extend_from_slice(b",\"teach_point_order\":");
    out.extend_from_slice(itoa(u64::from(flags.teach_point_order)).as_bytes());
    out.extend_from_slice(b",\"waiting_for_avg\":");
    write_bool(&mut out, flags.waiting_for_avg);
    out.extend_from_slice(b",\"frame_valid\":");
    write_bool(&mut out, flags.frame_valid);
    out.push(b'}');
    out
}

fn itoa(value: u64) -> String {
    value.to_string()
}
