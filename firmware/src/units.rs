//! Unit conversions at the edges: the core works in SI (rad, rad/s, m/s²) inside.

/// Standard gravity in m/s², the unit the MPU6050's accelerometer scale is given in.
pub const STANDARD_GRAVITY: f32 = 9.806_65;

/// Degrees → radians.
#[inline]
pub fn deg_to_rad(deg: f32) -> f32 {
    deg * (core::f32::consts::PI / 180.0)
}

/// Radians → degrees.
#[inline]
pub fn rad_to_deg(rad: f32) -> f32 {
    rad * (180.0 / core::f32::consts::PI)
}

/// An angle wrapped into (−π, π], rad: a heading change, or the step between two headings.
#[inline]
pub fn wrap_angle(a: f32) -> f32 {
    let w = libm::remainderf(a, core::f32::consts::TAU);
    if w <= -core::f32::consts::PI {
        w + core::f32::consts::TAU
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angles_wrap_into_the_half_open_circle() {
        use core::f32::consts::PI;
        assert_eq!(wrap_angle(0.5), 0.5);
        assert!((wrap_angle(3.0 * PI + 0.5) - (0.5 - PI)).abs() < 1e-5);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-6);
        assert!((wrap_angle(PI) - PI).abs() < 1e-6);
        assert!((wrap_angle(-7.0) - (-7.0 + 2.0 * PI)).abs() < 1e-5);
    }

    #[test]
    fn degrees_round_trip() {
        assert!((deg_to_rad(180.0) - core::f32::consts::PI).abs() < 1e-6);
        assert!((rad_to_deg(deg_to_rad(37.5)) - 37.5).abs() < 1e-4);
    }
}
