//! Epersist on an ESP32-C3 (see the README's wiring table): every 5 ms read the MPU6050, run the
//! core's `Robot` tick (sensing → PID or the embedded fixed-point policy → safety), drive the
//! L298N through four LEDC channels, feed the watchdog; the command link is the USB serial port.
#![no_std]
#![no_main]

use esp_backtrace as _;
use esp_hal::analog::adc::{Adc, AdcConfig, Attenuation};
use esp_hal::clock::CpuClock;
use esp_hal::delay::Delay;
use esp_hal::gpio::DriveMode as PinDrive;
use esp_hal::i2c::master::{Config as I2cConfig, I2c};
use esp_hal::ledc::channel::{self, ChannelIFace};
use esp_hal::ledc::timer::{self, TimerIFace};
use esp_hal::ledc::{LSGlobalClkSource, Ledc, LowSpeed};
use esp_hal::main;
use esp_hal::time::{Duration, Instant, Rate};
use esp_hal::timer::timg::{MwdtStage, TimerGroup};
use esp_hal::usb::usb_serial_jtag::UsbSerialJtag;

use epersist_firmware::app::{Robot, RobotConfig};
use epersist_firmware::defaults::{SHIPPED_GAINS, TABLE1_ESTIMATOR};
use epersist_firmware::l298n::{BrakeBridge, L298n};
use epersist_firmware::mpu6050::{self, Mpu6050, Mpu6050Config};
use epersist_firmware::{Actuation, Balance, ControlLoop, DriveMode, Sensing, SensingConfig};

esp_bootloader_esp_idf::esp_app_desc!();

/// Battery divider: 100 kΩ over 33 kΩ, so 7.4 V reads 1.84 V (ADC at 11 dB: up to ~2.5 V).
const DIVIDER: f32 = (100.0 + 33.0) / 33.0;

#[main]
fn main() -> ! {
    let peripherals = esp_hal::init(esp_hal::Config::default().with_cpu_clock(CpuClock::max()));
    let mut delay = Delay::new();

    let timg0 = TimerGroup::new(peripherals.TIMG0);
    let mut wdt = timg0.wdt;
    wdt.set_timeout(MwdtStage::Stage0, Duration::from_millis(100));
    wdt.enable();

    let i2c = I2c::new(
        peripherals.I2C0,
        I2cConfig::default().with_frequency(Rate::from_khz(400)),
    )
    .expect("I2C config")
    .with_sda(peripherals.GPIO4)
    .with_scl(peripherals.GPIO5);
    let mut imu = Mpu6050::new(i2c, mpu6050::ADDRESS);
    // Without the IMU there is nothing to balance with: keep retrying, motors never enabled.
    while imu.init(&Mpu6050Config::default(), &mut delay).is_err() {
        wdt.feed();
        delay.delay_millis(100);
    }

    let mut ledc = Ledc::new(peripherals.LEDC);
    ledc.set_global_slow_clock(LSGlobalClkSource::APBClk);
    let mut pwm_timer = ledc.timer::<LowSpeed>(timer::Number::Timer0);
    // 20 kHz, above hearing, with 10-bit resolution from the 80 MHz APB clock.
    pwm_timer
        .configure(timer::config::Config {
            duty: timer::config::Duty::Duty10Bit,
            clock_source: timer::LSClockSource::APBClk,
            frequency: Rate::from_khz(20),
        })
        .expect("PWM timer");
    let mut in1 = ledc.channel(channel::Number::Channel0, peripherals.GPIO6);
    let mut in2 = ledc.channel(channel::Number::Channel1, peripherals.GPIO7);
    let mut in3 = ledc.channel(channel::Number::Channel2, peripherals.GPIO10);
    let mut in4 = ledc.channel(channel::Number::Channel3, peripherals.GPIO1);
    let pwm_config = channel::config::Config {
        timer: &pwm_timer,
        duty_pct: 0,
        drive_mode: PinDrive::PushPull,
    };
    in1.configure(pwm_config).expect("PWM channel IN1");
    in2.configure(pwm_config).expect("PWM channel IN2");
    in3.configure(pwm_config).expect("PWM channel IN3");
    in4.configure(pwm_config).expect("PWM channel IN4");
    let motors = L298n {
        left: BrakeBridge::new(in1, in2).expect("left bridge"),
        right: BrakeBridge::new(in3, in4).expect("right bridge"),
    };

    let mut adc_config = AdcConfig::new();
    let mut battery_pin = adc_config.enable_pin(peripherals.GPIO0, Attenuation::_11dB);
    let mut adc = Adc::new(peripherals.ADC1, adc_config);

    let sensing = Sensing::new(SensingConfig::default()).expect("sensing config");
    let balance = Balance::new(
        SHIPPED_GAINS,
        TABLE1_ESTIMATOR,
        epersist_policy::CONTROL_DT * epersist_policy::DECISION_TICKS as f32,
    )
    .expect("balance config");
    let policy = epersist_policy::runner().expect("embedded policy");
    let control = ControlLoop::new(
        sensing,
        Actuation::new(Actuation::DEFAULT_DEAD_ZONE, DriveMode::Brake).expect("actuation"),
        balance,
        policy,
        epersist_policy::DECISION_TICKS,
        epersist_policy::ACTION_HISTORY,
    )
    .expect("control loop");
    let mut robot = Robot::new(imu, motors, control, RobotConfig::default());

    let mut link = UsbSerialJtag::new(peripherals.USB_DEVICE);
    let period = Duration::from_micros((epersist_policy::CONTROL_DT * 1e6) as u64);
    let start = Instant::now();
    let mut next = start + period;
    loop {
        while Instant::now() < next {}
        next += period;
        let now_us = (Instant::now() - start).as_micros() as u32;
        // 12-bit reading at 11 dB attenuation, ~2.5 V full scale (uncalibrated).
        // A oneshot conversion reports "not yet" until done; a few polls suffice.
        let mut battery = None;
        for _ in 0..64 {
            if let Ok(raw) = adc.read_oneshot(&mut battery_pin) {
                battery = Some(f32::from(raw) / 4095.0 * 2.5 * DIVIDER);
                break;
            }
        }
        robot.tick(now_us, battery);
        while let Ok(b) = link.read_byte() {
            robot.receive(&[b], |reply| {
                let _ = link_write(&mut link, reply);
            });
        }
        if let Some(t) = robot.telemetry_due() {
            let mut line = epersist_firmware::protocol::Reply::<96>::default();
            let _ = t.write(&mut line);
            let _ = link_write(&mut link, line.as_str());
        }
        wdt.feed();
    }
}

fn link_write(link: &mut UsbSerialJtag<'_, esp_hal::Blocking>, line: &str) -> Result<(), ()> {
    link.write(line.as_bytes()).map_err(|_| ())?;
    link.write(b"\n").map_err(|_| ())
}
