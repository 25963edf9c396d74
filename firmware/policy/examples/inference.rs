//! Runs the embedded policy N times (N from the first argument) for instruction counting:
//! `valgrind --tool=callgrind` at N and N + 1000 gives instructions per inference as the
//! difference / 1000 (the guide's export chapter, "Cost on the chip").

fn main() {
    let n: u32 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(1000);
    let mut runner = epersist_policy::runner().expect("the embedded policy is valid");
    let mut sum = 0.0f32;
    for k in 0..n {
        // Observations inside the training range, different every call.
        let x = (k % 200) as f32 / 200.0 - 0.5;
        let obs = [0.3 * x, 2.0 * x, -x, 0.5 * x];
        sum += epersist_firmware::PolicyFn::act(&mut runner, std::hint::black_box(&obs))
            .unwrap_or(0.0);
    }
    println!("{n} inferences, checksum {sum}");
}
