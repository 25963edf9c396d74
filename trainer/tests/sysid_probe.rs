use epersist_firmware::protocol::Link;
use epersist_firmware::{Mode, PolicyFn};
use epersist_trainer::config::{EnvName, TrainConfig};
use epersist_trainer::sim_robot::SimRobot;
use epersist_trainer::sysid::fit::{self, Param};
use epersist_trainer::sysid::log::{CaptureLog, LogRow};
use epersist_trainer::sysid::model::{Model, Predictor};

struct Nop;
impl PolicyFn for Nop {
    fn act(&mut self, _: &[f32]) -> Option<f32> {
        Some(0.0)
    }
}

#[test]
#[ignore]
fn probe() {
    let mut cfg = TrainConfig::defaults_for(EnvName::Twsbr).sim;
    cfg.randomize.enabled = false;
    let truth = {
        let mut p = cfg.robot.clone();
        p.body_com_height *= 1.3;
        p.pendulum_height *= 1.3;
        p.motor_stall_torque *= 0.75;
        p.motor_dead_zone = 0.3;
        p
    };
    cfg.robot = truth.clone();
    cfg.latency_ticks = 1;
    let mut sim = SimRobot::new(&cfg, 11, 0.0, Nop, Mode::Pid, |_| {}).unwrap();
    sim.robot_mut().receive(b"LOG 1\n", Link::Wired, |_| {});
    sim.hold_until_armed(2000).unwrap();
    let mut rows = Vec::new();
    let amp: f32 = std::env::var("AMP").ok().and_then(|v| v.parse().ok()).unwrap_or(0.15);
    let line = format!("EXCITE {amp} 60 5\n");
    let mut r = String::new();
    sim.robot_mut().receive(line.as_bytes(), Link::Wired, |x| r = x.to_string());
    println!("{r}");
    for k in 0..12000u32 {
        if k % 100 == 0 {
            sim.robot_mut().receive(b"PING\n", Link::Wired, |_| {});
        }
        sim.step();
        let mut f = sim.robot().log_due().unwrap();
        if std::env::var("TRUEPITCH").is_ok() {
            f.pitch_deg = sim.env().truth().pitch.to_degrees();
        }
        if std::env::var("TRUERATE").is_ok() {
            f.rate_dps = sim.env().truth().pitch_rate.to_degrees();
        }
        rows.push(LogRow { host_s: k as f64 * 0.005, frame: f });
    }
    let log = CaptureLog { tick_hz: 200, rows };
    let maxp = log.rows.iter().map(|r| r.frame.pitch_deg.abs()).fold(0.0, f32::max);
    println!("max pitch {maxp}");
    let contract = epersist_env::robot::loop_config(&cfg, epersist_firmware::defaults::SHIPPED_GAINS).unwrap();
    let pred = Predictor::new(&log, &contract.sensing, epersist_firmware::DriveMode::Brake, 7.4);
    let defaults = TrainConfig::defaults_for(EnvName::Twsbr).sim.robot;
    let start = Model { params: defaults.clone(), latency: 0, pitch_offset: 0.0 };
    let truth_m = Model { params: truth.clone(), latency: 1, pitch_offset: 0.0 };
    let n = pred.segments();
    println!("segments {n}; cost default {:.3e} truth {:.3e}", pred.cost(&start, 0..n), pred.cost(&truth_m, 0..n));
    for lat in 0..4 {
        let mut m = truth_m.clone();
        m.latency = lat;
        println!("truth at latency {lat}: {:.3e}", pred.cost(&m, 0..n));
    }
    let t = std::time::Instant::now();
    let f = fit::fit(&pred, &start, &Param::ALL, 0..=3).unwrap();
    println!("fit in {:?}, evals {}", t.elapsed(), f.evaluations);
    println!("latency {} costs {:?}", f.model.latency, f.latency_costs);
    let tm = Model { params: truth, latency: 1, pitch_offset: 0.0 };
    for e in &f.estimates {
        println!("{:?} start {:.4} fit {:.4} ± {:.4} truth {:.4} id {}", e.param, e.start, e.value, e.sigma, e.param.value(&tm), e.identified);
    }
    println!("held out {:.4} -> {:.4}", f.held_out_before, f.held_out_after);
}
