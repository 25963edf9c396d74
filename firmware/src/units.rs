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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degrees_round_trip() {
        assert!((deg_to_rad(180.0) - core::f32::consts::PI).abs() < 1e-6);
        assert!((rad_to_deg(deg_to_rad(37.5)) - 37.5).abs() < 1e-4);
    }
}
