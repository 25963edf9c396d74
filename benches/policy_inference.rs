//! Policy inference per control step: the float MLP against the fixed-point kernel (q15, q7), on
//! the reference policy and rollout-like observations.

use std::path::PathBuf;

use criterion::{Criterion, criterion_group, criterion_main};
use epersist_checkpoint::{Checkpoint, Policy};
use epersist_export::quantize::{QFormat, quantize};

fn bench(c: &mut Criterion) {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("firmware/policy/reference.safetensors");
    let ck = Checkpoint::load(&path).expect("reference checkpoint");
    let obs: Vec<[f32; 4]> = (0..256)
        .map(|k| {
            let x = k as f32 / 256.0 - 0.5;
            [0.3 * x, 2.0 * x, -x, 0.5 * x]
        })
        .collect();
    let mut g = c.benchmark_group("policy_inference");
    let mut float = Policy::from_checkpoint(&ck).expect("policy");
    let mut a = [0.0f32];
    let mut i = 0;
    g.bench_function("f32", |b| {
        b.iter(|| {
            i = (i + 1) % obs.len();
            float.act(std::hint::black_box(&obs[i]), &mut a);
            a[0]
        })
    });
    for format in [QFormat::Q15, QFormat::Q7] {
        let q = quantize(&ck, format, None).expect("quantise");
        q.with_policy(|p| {
            let mut input = [0i16; 4];
            let mut scratch = vec![0i16; 2 * p.mlp.max_width()];
            let mut i = 0;
            g.bench_function(format.name(), |b| {
                b.iter(|| {
                    i = (i + 1) % obs.len();
                    p.act(std::hint::black_box(&obs[i]), &mut input, &mut scratch)
                })
            });
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
