//! `tracker_homing_native`: the per-sample path of tracker-homing in one call.
//!
//! `home(payload, max_bytes, state, seq_default, stamp_default)` parses a raw sample, runs
//! every check of the Python reader, applies the tracker's transform, and writes the homed
//! JSON; it returns a `Homed` or the reject reason (a str). `state` is a `TransformState`:
//! immutable, the service builds a new one when a command or the reference changes the
//! homing, the zero or the correction. `parse` is the reader alone, for samples that go to
//! the Python core (while an averaging window is open). The Python modules it mirrors are
//! the reference: `wire/raw_json.py`, `core/samples.py`, `core/geometry.py` (PoseTransform),
//! `core/homing.py` (TrackerHoming.feed), `core/rotations.py`, `wire/pose_json.py`.

use pyo3::prelude::*;
use pyo3::types::PyBytes;

mod json_read;
mod pose_json;
mod rotations;
mod sample;

use pose_json::{encode_pose, json_string, Flags, PoseFields};
use rotations::{
    matrix_to_zyx_deg, quat_multiply, quat_normalize, quat_to_matrix, Mat3, Quat, Vec3,
};

type Py3 = (f64, f64, f64);
type Py4 = (f64, f64, f64, f64);
type PyMat = (Py3, Py3, Py3);

fn vec3(v: &Vec3) -> Py3 {
    (v[0], v[1], v[2])
}

fn quat(q: &Quat) -> Py4 {
    (q[0], q[1], q[2], q[3])
}

/// The transform in force for one tracker and the flags copied into its poses (immutable).
///
/// `a` (3x3, row-major) and `t` [m] give `p_out = A p_b - t`; `q_left`, `q_right` (w, x, y, z)
/// give `q_out = q_left ⊗ q_b,tr ⊗ q_right`, as `PoseTransform` holds them.
#[pyclass(frozen, module = "tracker_homing_native")]
struct TransformState {
    tracker_json: Vec<u8>,
    a: Mat3,
    t: Vec3,
    q_left: Quat,
    q_right: Quat,
    flags: Flags,
}

#[pymethods]
impl TransformState {
    #[new]
    #[allow(clippy::too_many_arguments)]
    fn new(
        tracker: &str,
        a: PyMat,
        t: Py3,
        q_left: Py4,
        q_right: Py4,
        home_done: bool,
        zero_done: bool,
        teach_point_order: u8,
        frame_valid: bool,
    ) -> Self {
        let row = |r: Py3| [r.0, r.1, r.2];
        TransformState {
            tracker_json: json_string(tracker),
            a: [row(a.0), row(a.1), row(a.2)],
            t: [t.0, t.1, t.2],
            q_left: [q_left.0, q_left.1, q_left.2, q_left.3],
            q_right: [q_right.0, q_right.1, q_right.2, q_right.3],
            flags: Flags {
                home_done,
                zero_done,
                teach_point_order,
                waiting_for_avg: false,
                frame_valid,
            },
        }
    }
}

/// One homed sample: the JSON and what the listeners need, plus the raw sample's fields.
///
/// `seq`, `stamp` [s], `position` [m], `orientation` (w, x, y, z, w >= 0), `rotmat`, `zyx_deg`
/// [deg] are the output pose's; `raw_seq`, `raw_stamp` (None when the sample had none),
/// `raw_position`, `raw_orientation` the accepted raw sample's.
#[pyclass(frozen, get_all, module = "tracker_homing_native")]
struct Homed {
    json: Py<PyBytes>,
    seq: u64,
    stamp: f64,
    position: Py3,
    orientation: Py4,
    rotmat: PyMat,
    zyx_deg: Py3,
    home_done: bool,
    raw_seq: Option<u64>,
    raw_stamp: Option<f64>,
    raw_position: Py3,
    raw_orientation: Py4,
}

/// The raw sample as `(position, orientation, stamp, seq)`, or the reject reason.
#[pyfunction]
fn parse(py: Python<'_>, payload: &[u8], max_bytes: usize) -> PyResult<Py<PyAny>> {
    match sample::parse_raw(payload, max_bytes) {
        Ok(s) => Ok((vec3(&s.position), quat(&s.orientation), s.stamp, s.seq)
            .into_pyobject(py)?
            .into_any()
            .unbind()),
        Err(reason) => Ok(pyo3::types::PyString::intern(py, reason)
            .into_any()
            .unbind()),
    }
}

/// The homed sample of `payload` under `state`, or the reject reason. `seq_default` and
/// `stamp_default` [s] stand in for a sample without seq or stamp. No averaging window may
/// be open (`waiting_for_avg` is written false).
#[pyfunction]
fn home(
    py: Python<'_>,
    payload: &[u8],
    max_bytes: usize,
    state: &TransformState,
    seq_default: u64,
    stamp_default: f64,
) -> PyResult<Py<PyAny>> {
    let s = match sample::parse_raw(payload, max_bytes) {
        Ok(s) => s,
        Err(reason) => {
            return Ok(pyo3::types::PyString::intern(py, reason)
                .into_any()
                .unbind())
        }
    };
    let [[a00, a01, a02], [a10, a11, a12], [a20, a21, a22]] = state.a;
    let [x, y, z] = s.position;
    let [tx, ty, tz] = state.t;
    let position = [
        a00 * x + a01 * y + a02 * z - tx,
        a10 * x + a11 * y + a12 * z - ty,
        a20 * x + a21 * y + a22 * z - tz,
    ];
    let q = quat_normalize(&quat_multiply(
        &quat_multiply(&state.q_left, &s.orientation),
        &state.q_right,
    ));
    let rotmat = quat_to_matrix(&q);
    let zyx = matrix_to_zyx_deg(&rotmat);
    let seq = s.seq.unwrap_or(seq_default);
    let stamp = s.stamp.unwrap_or(stamp_default);
    let json = encode_pose(
        &PoseFields {
            tracker_json: &state.tracker_json,
            seq,
            stamp,
            position: &position,
            orientation: &q,
            rotmat: &rotmat,
            zyx_deg: &zyx,
        },
        &state.flags,
    );
    let homed = Homed {
        json: PyBytes::new(py, &json).unbind(),
        seq,
        stamp,
        position: vec3(&position),
        orientation: quat(&q),
        rotmat: (vec3(&rotmat[0]), vec3(&rotmat[1]), vec3(&rotmat[2])),
        zyx_deg: vec3(&zyx),
        home_done: state.flags.home_done,
        raw_seq: s.seq,
        raw_stamp: s.stamp,
        raw_position: vec3(&s.position),
        raw_orientation: quat(&s.orientation),
    };
    Ok(Py::new(py, homed)?.into_any())
}

#[pymodule]
fn tracker_homing_native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<TransformState>()?;
    m.add_class::<Homed>()?;
    m.add_function(wrap_pyfunction!(parse, m)?)?;
    m.add_function(wrap_pyfunction!(home, m)?)?;
    Ok(())
}
