//! The per-sample rotation formulas of `core/rotations.py`, written with the same operations
//! in the same order, so that they give the same doubles.

pub type Vec3 = [f64; 3];
pub type Quat = [f64; 4];
pub type Mat3 = [[f64; 3]; 3];

/// Hamilton product `a ⊗ b` of (w, x, y, z) quaternions.
pub fn quat_multiply(a: &Quat, b: &Quat) -> Quat {
    let [aw, ax, ay, az] = *a;
    let [bw, bx, by, bz] = *b;
    [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]
}

/// Unit quaternion with w >= 0.
pub fn quat_normalize(q: &Quat) -> Quat {
    let [w, x, y, z] = *q;
    let mut n = (w * w + x * x + y * y + z * z).sqrt();
    if w < 0.0 {
        n = -n;
    }
    [w / n, x / n, y / n, z / n]
}

/// Rotation matrix (row-major) of a unit quaternion.
pub fn quat_to_matrix(q: &Quat) -> Mat3 {
    let [w, x, y, z] = *q;
    let (xx, yy, zz) = (x * x, y * y, z * z);
    let (xy, xz, yz) = (x * y, x * z, y * z);
    let (wx, wy, wz) = (w * x, w * y, w * z);
    [
        [1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)],
        [2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)],
        [2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)],
    ]
}

/// Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method).
pub fn matrix_to_quat(r: &Mat3) -> Quat {
    let [[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]] = *r;
    let trace = r00 + r11 + r22;
    let q = if trace >= r00 && trace >= r11 && trace >= r22 {
        let s = 2.0 * (1.0 + trace).sqrt();
        [0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s]
    } else if r00 >= r11 && r00 >= r22 {
        let s = 2.0 * (1.0 + r00 - r11 - r22).sqrt();
        [(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s]
    } else if r11 >= r22 {
        let s = 2.0 * (1.0 + r11 - r00 - r22).sqrt();
        [(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s]
    } else {
        let s = 2.0 * (1.0 + r22 - r00 - r11).sqrt();
        [(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s]
    };
    quat_normalize(&q)
}

/// `hypot(x, y)` rounded as CPython's `math.hypot` rounds it (3.11 on: correctly rounded but
/// for inputs within ~2^-100 of a rounding boundary): the sum of squares in double-double,
/// its square root corrected by one Newton step. glibc's `hypot` is not always so.
pub fn hypot(x: f64, y: f64) -> f64 {
    let (x, y) = (x.abs(), y.abs());
    if x.is_infinite() || y.is_infinite() {
        return f64::INFINITY;
    }
    if x.is_nan() || y.is_nan() {
        return f64::NAN;
    }
    let big = x.max(y);
    if big == 0.0 {
        return 0.0;
    }
    // Scale by a power of two so that the larger lies in [1, 2): exact, no under/overflow.
    let exponent = ((big.to_bits() >> 52) & 0x7ff) as i32 - 1023;
    let exponent = if exponent == -1023 { -1022 } else { exponent }; // subnormal
    let scale = f64::powi(2.0, -exponent);
    let (xs, ys) = (big * scale, x.min(y) * scale);
    let (p1, p2) = (xs * xs, ys * ys);
    let (e1, e2) = (xs.mul_add(xs, -p1), ys.mul_add(ys, -p2));
    let s = p1 + p2;
    let t = (p1 - s) + p2; // the sum's rounding error (fast two-sum: p1 >= p2)
    let lo = t + e1 + e2;
    let h = (s + lo).sqrt();
    let residual = (-h).mul_add(h, s) + lo;
    (h + residual / (2.0 * h)) / scale
}

/// ZYX Euler angles (gamma, beta, alpha) [deg] of a rotation matrix, as `matrix_to_zyx_deg`.
pub fn matrix_to_zyx_deg(r: &Mat3) -> Vec3 {
    const GIMBAL_COS: f64 = 1e-12;
    let rad_to_deg = 180.0 / std::f64::consts::PI; // CPython's math.degrees factor
    let [[r00, r01, r02], [r10, r11, r12], [r20, _, _]] = *r;
    let cos_beta = hypot(r00, r10);
    let beta = (-r20).atan2(cos_beta);
    let (gamma, alpha) = if cos_beta < GIMBAL_COS {
        ((-r01).atan2(r11), 0.0)
    } else {
        let gamma = r10.atan2(r00);
        let (sg, cg) = (gamma.sin(), gamma.cos());
        (gamma, (sg * r02 - cg * r12).atan2(cg * r11 - sg * r01))
    };
    let (gamma_deg, alpha_deg) = (gamma * rad_to_deg, alpha * rad_to_deg);
    [
        if gamma_deg <= -180.0 {
            180.0
        } else {
            gamma_deg
        },
        beta * rad_to_deg,
        if alpha_deg <= -180.0 {
            180.0
        } else {
            alpha_deg
        },
    ]
}
