//! Counts retired instructions per inference of the embedded policy on RV32IMC under
//! `qemu-system-riscv32 -icount shift=0` (instret then counts instructions exactly), prints the
//! result on the virt machine's UART and powers off.
#![no_std]
#![no_main]

use core::arch::global_asm;
use core::fmt::Write;

use epersist_firmware::PolicyFn;

global_asm!(
    ".section .text.start",
    ".global _start",
    "_start:",
    "la sp, _stack_top",
    "la t0, _sbss",
    "la t1, _ebss",
    "1: bgeu t0, t1, 2f",
    "sw zero, 0(t0)",
    "addi t0, t0, 4",
    "j 1b",
    "2: call main",
    "3: j 3b",
);

const UART: *mut u8 = 0x1000_0000 as *mut u8;
const FINISHER: *mut u32 = 0x0010_0000 as *mut u32;

struct Uart;
impl Write for Uart {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        for b in s.bytes() {
            // SAFETY: the virt machine's 16550 transmit register; qemu never reports it busy.
            unsafe { UART.write_volatile(b) };
        }
        Ok(())
    }
}

fn instret() -> u32 {
    let v: u32;
    // SAFETY: reading the user-level instret counter has no side effects.
    unsafe { core::arch::asm!("csrr {0}, instret", out(reg) v) };
    v
}

fn run(n: u32) -> (u32, f32) {
    let mut runner = epersist_policy::runner().expect("valid policy");
    // Observations inside the training range, computed before counting (soft float on RV32):
    // each feature a different multiple of one sweep, whatever the policy's layout.
    const SCALE: [f32; 8] = [0.3, 2.0, -0.2, 0.1, 0.1, -1.0, 0.5, 0.8];
    let mut table = [[0.0f32; epersist_policy::OBS_DIM]; 200];
    for (k, o) in table.iter_mut().enumerate() {
        let x = k as f32 / 200.0 - 0.5;
        for (j, v) in o.iter_mut().enumerate() {
            *v = SCALE[j % SCALE.len()] * x;
        }
    }
    let mut outs = [0.0f32; 200];
    let start = instret();
    for k in 0..n as usize {
        let i = k % 200;
        outs[i] = runner
            .act(core::hint::black_box(&table[i]))
            .expect("an observation of the policy's length");
    }
    let count = instret().wrapping_sub(start);
    (count, core::hint::black_box(outs).iter().sum())
}

/// Instructions for `n` whole decisions of the firmware loop in policy mode — every tick of a
/// decision period: sensing (conversion, zeroing offsets, the complementary filter's soft-float
/// `atan2f`), the observation, inference, actuation with turn mixing and battery compensation —
/// after the gyro has been zeroed (not counted), on slowly varying samples of a robot near
/// upright; returns the count and a checksum of the duties.
fn decisions(n: u32) -> (u32, f32) {
    use epersist_firmware::{ControlLoop, Mode, RawSample, Tick};
    let runner = epersist_policy::runner().expect("valid policy");
    let mut ctl = ControlLoop::from_config(&epersist_policy::LOOP, runner).expect("valid LOOP");
    ctl.set_mode(Mode::Policy);
    let still = RawSample {
        accel: [0, 300, 16_000],
        gyro: [5, -3, 2],
    };
    while ctl.tick(&still, Some(7.4)) == Tick::Calibrating {}
    let ticks = n * epersist_policy::LOOP.decision_ticks;
    let mut samples = [still; 64];
    for (k, s) in samples.iter_mut().enumerate() {
        let w = k as i16 - 32;
        s.accel[1] = 300 + 20 * w;
        s.gyro[0] = 3 * w;
    }
    let mut sum = 0.0f32;
    let start = instret();
    for k in 0..ticks as usize {
        if let Tick::Drive { left, .. } =
            ctl.tick(core::hint::black_box(&samples[k % 64]), Some(7.4))
        {
            sum += left.signed_duty();
        }
    }
    (instret().wrapping_sub(start), core::hint::black_box(sum))
}

#[unsafe(no_mangle)]
extern "C" fn main() -> ! {
    let (one, _) = run(1);
    let (many, sum) = run(1001);
    let per = (many - one) / 1000;
    let _ = writeln!(
        Uart,
        "rv32imc: {per} instructions per inference ({} MACs; checksum {sum})",
        epersist_policy::MACS
    );
    let (one, _) = decisions(1);
    let (many, sum) = decisions(1001);
    let _ = writeln!(
        Uart,
        "rv32imc: {} instructions per decision ({} ticks: sensing, inference, actuation; checksum {sum})",
        (many - one) / 1000,
        epersist_policy::LOOP.decision_ticks
    );
    // SAFETY: the virt machine's test finisher: 0x5555 powers off with exit status 0.
    unsafe { FINISHER.write_volatile(0x5555) };
    halt()
}

/// Waits for interrupts forever (qemu has powered off by then).
fn halt() -> ! {
    loop {
        // SAFETY: `wfi` only pauses the hart.
        unsafe { core::arch::asm!("wfi") };
    }
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    let _ = writeln!(Uart, "panic");
    // SAFETY: as above; 0x3333 with code 1 is a failing exit.
    unsafe { FINISHER.write_volatile((1 << 16) | 0x3333) };
    halt()
}
