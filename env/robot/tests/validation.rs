//! The robot's `validate` and the validation table are one: every numeric setting of the
//! robot environment's configuration (its robot's parameters included) past the table's range
//! is refused by the environment itself, naming the key, with no other list of bounds to
//! disagree.

use epersist_robot::{RobotEnvConfig, RobotParams};
use serde_json::Value;

/// Every numeric leaf of `v` as (dotted key, JSON pointer).
fn leaves(v: &Value, key: &str, pointer: &str, out: &mut Vec<(String, String)>) {
    match v {
        Value::Object(m) => {
            for (k, child) in m {
                let key = if key.is_empty() {
                    k.clone()
                } else {
                    format!("{key}.{k}")
                };
                leaves(child, &key, &format!("{pointer}/{k}"), out);
            }
        }
        Value::Array(items) => {
            for (i, item) in items.iter().enumerate() {
                leaves(item, key, &format!("{pointer}/{i}"), out);
            }
        }
        Value::Number(_) => out.push((key.to_string(), pointer.to_string())),
        _ => {}
    }
}

#[test]
fn every_robot_setting_past_the_tables_range_is_refused_by_the_environment_by_name() {
    let defaults = serde_json::to_value(RobotEnvConfig::default()).unwrap();
    let mut keys = Vec::new();
    leaves(&defaults, "sim", "", &mut keys);
    assert!(keys.len() > 50, "only {} numeric settings", keys.len());
    let mut refused = 0;
    for (key, pointer) in &keys {
        let rule = epersist_ranges::rule(key)
            .unwrap_or_else(|| panic!("`{key}` has no range in the validation table"));
        let past = [rule.hi * 2.0 + 1.0, rule.lo - 1.0];
        for value in past.into_iter().filter(|v| v.abs() < 1e12) {
            let mut doc = defaults.clone();
            *doc.pointer_mut(pointer).unwrap() = serde_json::json!(value);
            // A value its type cannot hold (a negative count) is refused before validation.
            let Ok(cfg) = serde_json::from_value::<RobotEnvConfig>(doc) else {
                continue;
            };
            let e = cfg
                .validate()
                .expect_err(&format!("`{key}` = {value} accepted"));
            assert_eq!(&e.key, key, "{e}");
            refused += 1;
        }
    }
    assert!(refused > 60, "only {refused} refusals");
}

#[test]
fn a_robots_parameters_are_checked_against_the_same_ranges() {
    let p = RobotParams {
        body_mass: 1e30,
        ..RobotParams::default()
    };
    let e = p.validate().unwrap_err();
    assert_eq!(e.field, "body_mass");
    assert!(e.to_string().contains("[0.001, 100] kg"), "{e}");
    let p = RobotParams {
        body_width: RobotParams::default().wheel_spacing,
        ..RobotParams::default()
    };
    assert_eq!(p.validate().unwrap_err().field, "body_width");
    assert!(RobotParams::default().validate().is_ok());
}
