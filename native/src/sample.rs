//! The raw-sample checks (contract §5), in the order of the Python reader
//! (`wire/raw_json.py`: `parse_raw`, then `core/samples.py`: `check_pose`), with its reject reasons.

use crate::json_read::{self, JsonError, Value};
use crate::rotations::{matrix_to_quat, Mat3, Quat, Vec3};

const NORM_TOLERANCE: f64 = 1e-3;
const MAX_ABS_POSITION_M: f64 = 1e7;
const MAX_ABS_STAMP_S: f64 = 1e11;
const SEQ_LIMIT: u64 = 1 << 63;

pub const TOO_LARGE: &str = "too_large";
pub const NOT_JSON: &str = "not_json";
pub const NON_FINITE: &str = "non_finite";
pub const NOT_OBJECT: &str = "not_object";
pub const BAD_POSITION: &str = "bad_position";
pub const BAD_ORIENTATION: &str = "bad_orientation";
pub const BAD_QUATERNION_NORM: &str = "bad_quaternion_norm";
pub const NOT_ROTATION: &str = "not_rotation";
pub const BAD_STAMP: &str = "bad_stamp";
pub const STAMP_NOT_SECONDS: &str = "stamp_not_seconds";
pub const BAD_SEQ: &str = "bad_seq";

/// An accepted raw pose: position p_b [m], unit quaternion q_b,tr (w, x, y, z) as normalised
/// by the checks (its sign as sent), stamp [s] and seq when the sample had them.
pub struct Sample {
    pub position: Vec3,
    pub orientation: Quat,
    pub stamp: Option<f64>,
    pub seq: Option<u64>,
}

enum Orientation {
    Quaternion(Quat),
    Matrix(Mat3),
}

fn number(value: Option<&Value>, reason: &'static str) -> Result<f64, &'static str> {
    value.and_then(Value::number).ok_or(reason)
}

fn position(doc: &Value) -> Result<Vec3, &'static str> {
    match doc.get("position") {
        Some(obj @ Value::Object(_)) => Ok([
            number(obj.get("x"), BAD_POSITION)?,
            number(obj.get("y"), BAD_POSITION)?,
            number(obj.get("z"), BAD_POSITION)?,
        ]),
        _ => Err(BAD_POSITION),
    }
}

fn quaternion(obj: &Value) -> Result<Quat, &'static str> {
    match obj {
        Value::Object(_) => Ok([
            number(obj.get("w"), BAD_ORIENTATION)?,
            number(obj.get("x"), BAD_ORIENTATION)?,
            number(obj.get("y"), BAD_ORIENTATION)?,
            number(obj.get("z"), BAD_ORIENTATION)?,
        ]),
        _ => Err(BAD_ORIENTATION),
    }
}

fn rotmat(obj: &Value) -> Result<Mat3, &'static str> {
    let Value::Array(rows) = obj else {
        return Err(BAD_ORIENTATION);
    };
    if rows.len() != 3 {
        return Err(BAD_ORIENTATION);
    }
    let mut m = [[0.0; 3]; 3];
    for (out, row) in m.iter_mut().zip(rows) {
        let Value::Array(values) = row else {
            return Err(BAD_ORIENTATION);
        };
        if values.len() != 3 {
            return Err(BAD_ORIENTATION);
        }
        for (o, v) in out.iter_mut().zip(values) {
            *o = v.number().ok_or(BAD_ORIENTATION)?;
        }
    }
    Ok(m)
}

fn read(doc: &Value) -> Result<Sample, &'static str> {
    if !matches!(doc, Value::Object(_)) {
        return Err(NOT_OBJECT);
    }
    let position = position(doc)?;
    let orientation = match (doc.get("orientation"), doc.get("rotmat")) {
        (Some(q), None) => Orientation::Quaternion(quaternion(q)?),
        (None, Some(m)) => Orientation::Matrix(rotmat(m)?),
        _ => return Err(BAD_ORIENTATION),
    };
    let stamp = match doc.get("stamp") {
        None => None,
        Some(v) => Some(v.number().ok_or(BAD_STAMP)?),
    };
    let seq = match doc.get("seq") {
        None => None,
        Some(Value::Unsigned(v)) if *v < SEQ_LIMIT => Some(*v),
        Some(Value::Signed(0)) => Some(0), // `-0`
        Some(_) => return Err(BAD_SEQ),
    };
    check_pose(position, orientation, stamp, seq)
}

/// `check_pose` of the Python reader: the value checks, then the normalised quaternion.
fn check_pose(
    position: Vec3,
    orientation: Orientation,
    stamp: Option<f64>,
    seq: Option<u64>,
) -> Result<Sample, &'static str> {
    let [x, y, z] = position;
    let finite = match &orientation {
        Orientation::Quaternion(q) => q.iter().all(|v| v.is_finite()),
        Orientation::Matrix(m) => m.iter().flatten().all(|v| v.is_finite()),
    };
    if !(finite && x.is_finite() && y.is_finite() && z.is_finite()) {
        return Err(NON_FINITE);
    }
    if x.abs().max(y.abs()).max(z.abs()) > MAX_ABS_POSITION_M {
        return Err(BAD_POSITION);
    }
    if let Some(s) = stamp {
        #[allow(clippy::neg_cmp_op_on_partial_ord)] // Python's `not abs(stamp) < MAX`: NaN too
        if !(s.abs() < MAX_ABS_STAMP_S) {
            return Err(if s.is_finite() {
                STAMP_NOT_SECONDS
            } else {
                NON_FINITE
            });
        }
    }
    let orientation = match orientation {
        Orientation::Quaternion([w, qx, qy, qz]) => {
            let norm = (w * w + qx * qx + qy * qy + qz * qz).sqrt();
            if (norm - 1.0).abs() > NORM_TOLERANCE {
                return Err(BAD_QUATERNION_NORM);
            }
            [w / norm, qx / norm, qy / norm, qz / norm]
        }
        Orientation::Matrix(m) => {
            let [[a, b, c], [d, e, f], [g, h, i]] = m;
            let gram = [
                a * a + d * d + g * g - 1.0,
                b * b + e * e + h * h - 1.0,
                c * c + f * f + i * i - 1.0,
                a * b + d * e + g * h,
                a * c + d * f + g * i,
                b * c + e * f + h * i,
                a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) - 1.0,
            ];
            if !gram.iter().all(|v| v.abs() <= NORM_TOLERANCE) {
                return Err(NOT_ROTATION);
            }
            matrix_to_quat(&m)
        }
    };
    Ok(Sample {
        position,
        orientation,
        stamp,
        seq,
    })
}

/// A validated sample, or the reason it was dropped (one of the Python reader's).
pub fn parse_raw(payload: &[u8], max_bytes: usize) -> Result<Sample, &'static str> {
    if payload.len() > max_bytes {
        return Err(TOO_LARGE);
    }
    match json_read::parse(payload) {
        Ok(doc) => read(&doc),
        Err(JsonError::NonFinite) => Err(NON_FINITE),
        Err(JsonError::NotJson) => Err(NOT_JSON),
    }
}
