//! Epersist on an ESP32-C3 (see the wiring table in the guide's board chapter, docs/src/board.md): every 5 ms read the MPU6050, run the
//! core's `Robot` tick (sensing → PID or the embedded fixed-point policy → safety), drive the
//! L298N through four LEDC channels and feed the watchdog. The command link is the core's line
//! protocol over BLE (Nordic UART Service, which phone terminal apps speak) and over the USB
//! serial port. The control loop runs on an interrupt-mode executor at a higher priority than
//! the BLE host (thread mode), so the host's work — the P-256 of an LE Secure Connections
//! pairing included — never delays a tick; the robot and the BLE line queue are shared through
//! critical-section mutexes held only for a few statements, never across an `.await`.
#![no_std]
#![no_main]

use core::cell::RefCell;

use critical_section::Mutex;
use esp_hal::interrupt::Priority;
use esp_rtos::embassy::InterruptExecutor;
use static_cell::StaticCell;

use embassy_futures::join::join;
use embassy_futures::select::{Either, select};
use embassy_time::{Duration, Instant, Ticker, Timer};
use esp_backtrace as _;
use esp_hal::analog::adc::{Adc, AdcConfig, Attenuation};
use esp_hal::clock::CpuClock;
use esp_hal::delay::Delay;
use esp_hal::gpio::DriveMode as PinDrive;
use esp_hal::i2c::master::{Config as I2cConfig, I2c};
use esp_hal::ledc::channel::{self, ChannelIFace};
use esp_hal::ledc::timer::{self, TimerIFace};
use esp_hal::ledc::{LSGlobalClkSource, Ledc, LowSpeed};
use esp_hal::time::Rate;
use esp_hal::timer::timg::{MwdtStage, TimerGroup};
use esp_hal::usb::usb_serial_jtag::UsbSerialJtag;
use esp_radio::ble::controller::BleConnector;
use trouble_host::prelude::*;

use epersist_firmware::app::{MAX_REPLY, Robot};
use epersist_firmware::l298n::{BrakeBridge, L298n};
use epersist_firmware::loop_config::check_wiring;
use epersist_firmware::mpu6050::{self, Mpu6050, Mpu6050Config};
use epersist_firmware::outbox::{Framed, Outbox};
use epersist_firmware::protocol::{self, Channel, LineBuffer, LineEvent, Link, MAX_LINE, Reply};
use epersist_firmware::{ControlLoop, DriveMode};
use epersist_policy::LOOP;

esp_bootloader_esp_idf::esp_app_desc!();

include!(concat!(env!("OUT_DIR"), "/passkey.rs"));

/// How this board's L298N is wired: PWM on IN1–IN4 with ENA/ENB high (the `BrakeBridge`s below).
/// Drive mode is wiring, so the build fails, naming both, if the embedded policy was trained for
/// the other one.
const WIRING: DriveMode = DriveMode::Brake;
const _: () = check_wiring(WIRING, LOOP.actuation.drive_mode());

/// Battery divider: 100 kΩ over 33 kΩ, so 7.4 V reads 1.84 V (ADC at 11 dB: up to ~2.5 V).
const DIVIDER: f32 = (100.0 + 33.0) / 33.0;

/// The GATT server: one Nordic UART Service.
#[gatt_server]
struct Server {
    nus: NordicUart,
}

/// Nordic UART Service: the phone writes lines to RX and subscribes to TX for replies and
/// telemetry.
#[gatt_service(uuid = "6E400001-B5A3-F393-E0A9-E50E24DCCA9E")]
struct NordicUart {
    #[characteristic(
        uuid = "6E400002-B5A3-F393-E0A9-E50E24DCCA9E",
        write,
        write_without_response
    )]
    rx: heapless::Vec<u8, MAX_LINE>,
    #[characteristic(uuid = "6E400003-B5A3-F393-E0A9-E50E24DCCA9E", notify)]
    tx: heapless::Vec<u8, MAX_REPLY>,
}

/// Lines waiting to be notified to the BLE client.
type BleLines = heapless::Deque<heapless::Vec<u8, MAX_REPLY>, 8>;

/// Shared between the control task (interrupt mode) and the BLE task (thread mode).
type Shared<T> = Mutex<RefCell<T>>;
type Pwm = channel::Channel<'static, LowSpeed>;
type BoardRobot = Robot<
    I2c<'static, esp_hal::Blocking>,
    BrakeBridge<Pwm, Pwm>,
    BrakeBridge<Pwm, Pwm>,
    epersist_policy::Runner,
>;
type BatteryAdc = Adc<'static, esp_hal::peripherals::ADC1<'static>, esp_hal::Blocking>;
type BatteryPin = esp_hal::analog::adc::AdcPin<
    esp_hal::peripherals::GPIO0<'static>,
    esp_hal::peripherals::ADC1<'static>,
>;
type Watchdog = esp_hal::timer::timg::Wdt<esp_hal::peripherals::TIMG1<'static>>;

static LEDC: StaticCell<Ledc<'static>> = StaticCell::new();
static PWM_TIMER: StaticCell<timer::Timer<'static, LowSpeed>> = StaticCell::new();
static ROBOT: StaticCell<Shared<SendRobot>> = StaticCell::new();

/// The robot, movable to the control task. Its LEDC channels hold `&dyn` timer references and
/// register blocks, which are not `Sync`; sound here because the ESP32-C3 has one core and every
/// access to the robot is inside a `critical_section::with` (interrupts off), so no two contexts
/// ever touch it at once.
struct SendRobot(BoardRobot);

// SAFETY: see `SendRobot`: one core, every access under a critical section.
unsafe impl Send for SendRobot {}
static BLE_LINES: StaticCell<Shared<BleLines>> = StaticCell::new();
static CONTROL_EXECUTOR: StaticCell<InterruptExecutor<2>> = StaticCell::new();

fn queue(lines: &Shared<BleLines>, line: &str) {
    let mut v = heapless::Vec::new();
    let _ = v.extend_from_slice(line.as_bytes());
    // A full queue drops the oldest line: telemetry must never block the control loop.
    critical_section::with(|cs| {
        let mut o = lines.borrow_ref_mut(cs);
        if o.is_full() {
            o.pop_front();
        }
        let _ = o.push_back(v);
    });
}

/// The control loop: every tick read the battery, run the robot's tick, answer USB and queue
/// telemetry — on the high-priority executor.
#[embassy_executor::task]
async fn control_task(
    robot: &'static Shared<SendRobot>,
    ble_lines: &'static Shared<BleLines>,
    mut usb: UsbSerialJtag<'static, esp_hal::Blocking>,
    mut adc: BatteryAdc,
    mut battery_pin: BatteryPin,
    mut wdt: Watchdog,
) {
    // USB replies, telemetry and log frames wait here, whole lines only:
    // `UsbSerialJtag::write` waits for a host that may not be there (on battery, driven over
    // BLE), so the tick only queues and drains as far as the FIFO takes bytes without waiting.
    // The FIFO holds 64 bytes and a log frame (`LOG 1`) is up to 102 every tick, so the queue is
    // drained at about 1 kHz, between ticks too.
    let mut usb_out = Outbox::<2048>::default();
    let period_us = (LOOP.tick_dt() * 1e6) as u64;
    let slices = drain_slices(period_us);
    let mut ticker = Ticker::every(Duration::from_micros(period_us / slices));
    let mut slice = 0;
    let start = Instant::now();
    loop {
        ticker.next().await;
        slice = (slice + 1) % slices;
        if slice == 0 {
            let now_us = start.elapsed().as_micros() as u32;
            // A oneshot conversion reports "not yet" until done; a few polls suffice.
            let mut battery = None;
            for _ in 0..64 {
                if let Ok(raw) = adc.read_oneshot(&mut battery_pin) {
                    battery = Some(f32::from(raw) / 4095.0 * 2.5 * DIVIDER);
                    break;
                }
            }
            let (usb_telemetry, ble_telemetry, log) = critical_section::with(|cs| {
                let r = &mut robot.borrow_ref_mut(cs).0;
                r.tick(now_us, battery);
                while let Ok(b) = usb.read_byte() {
                    r.receive(&[b], Link::Wired, |reply| {
                        usb_out.push_line(reply);
                    });
                }
                (
                    r.telemetry_due(Channel::Wired),
                    r.telemetry_due(Channel::Radio),
                    r.log_due(),
                )
            });
            // Each link its own stream (protocol version 3): `TELEM` over BLE never changes
            // the USB rate, nor the other way round.
            if let Some(t) = usb_telemetry {
                let mut line = Reply::<MAX_REPLY>::default();
                let _ = t.write(&mut line);
                usb_out.push_line(line.as_str());
            }
            if let Some(t) = ble_telemetry {
                let mut line = Reply::<MAX_REPLY>::default();
                let _ = t.write(&mut line);
                queue(ble_lines, line.as_str());
            }
            // The log is for the cable only (`LOG 1` is refused on BLE).
            if let Some(f) = log {
                let mut line = Reply::<MAX_REPLY>::default();
                let _ = f.write(&mut line);
                usb_out.push_line(line.as_str());
            }
            wdt.feed();
        }
        if usb_out.drain(|b| usb.write_byte_nb(b).is_ok()) > 0 {
            let _ = usb.flush_tx_nb();
        }
    }
}

/// Into how many slices of about 1 ms the control period is cut for draining USB (a divisor of
/// the period, so the control tick keeps its exact rate).
fn drain_slices(period_us: u64) -> u64 {
    (1..=(period_us / 1000).max(1))
        .rev()
        .find(|n| period_us.is_multiple_of(*n))
        .unwrap_or(1)
}

#[esp_rtos::main]
async fn main(_spawner: embassy_executor::Spawner) -> ! {
    let peripherals = esp_hal::init(esp_hal::Config::default().with_cpu_clock(CpuClock::max()));
    esp_alloc::heap_allocator!(size: 72 * 1024);
    let mut delay = Delay::new();

    let timg0 = TimerGroup::new(peripherals.TIMG0);
    esp_rtos::start(timg0.timer0, peripherals.FROM_CPU_INTR0);
    let timg1 = TimerGroup::new(peripherals.TIMG1);
    let mut wdt = timg1.wdt;
    wdt.set_timeout(MwdtStage::Stage0, esp_hal::time::Duration::from_millis(100));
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
    // Ranges, low-pass filter and sample rate as the loop contract says (Table 2 offsets).
    let imu_config = Mpu6050Config::for_sensing(&LOOP.sensing);
    while imu.init(&imu_config, &mut delay).is_err() {
        wdt.feed();
        delay.delay_millis(100);
    }

    let ledc = LEDC.init(Ledc::new(peripherals.LEDC));
    ledc.set_global_slow_clock(LSGlobalClkSource::APBClk);
    let pwm_timer = PWM_TIMER.init(ledc.timer::<LowSpeed>(timer::Number::Timer0));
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
        timer: &*pwm_timer,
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
    let battery_pin = adc_config.enable_pin(peripherals.GPIO0, Attenuation::_11dB);
    let adc = Adc::new(peripherals.ADC1, adc_config);

    // Everything the loop runs by (sensing, cadence, observation, actuation, estimator, gains,
    // battery compensation, safety limits) is the exported policy's LOOP: the loop it was
    // trained in.
    let policy = epersist_policy::runner().expect("embedded policy");
    let control = ControlLoop::from_config(&LOOP, policy).expect("control loop");
    let robot: &'static Shared<SendRobot> = ROBOT.init(Mutex::new(RefCell::new(SendRobot(
        Robot::new(imu, motors, control),
    ))));
    let outbox: &'static Shared<BleLines> =
        BLE_LINES.init(Mutex::new(RefCell::new(BleLines::new())));
    let usb = UsbSerialJtag::new(peripherals.USB_DEVICE);
    let executor = CONTROL_EXECUTOR.init(InterruptExecutor::new(peripherals.FROM_CPU_INTR2));
    executor
        .start(Priority::Priority2)
        .spawn(control_task(robot, outbox, usb, adc, battery_pin, wdt).expect("control task"));

    let connector = BleConnector::new(peripherals.BT, Default::default()).expect("BLE controller");
    let controller: ExternalController<_, 20> = ExternalController::new(connector);
    let mut resources: HostResources<DefaultPacketPool, 1, 2> = HostResources::new();
    // Passkey entry: the robot shows nothing, so the passkey is fixed at build time (build.rs)
    // and the phone's user types it. Bonds live in RAM only: after a reboot the phone pairs again.
    let stack = trouble_host::new(controller, &mut resources)
        .set_random_address(Address::random([0xE9, 0x5E, 0x7A, 0x51, 0x57, 0xC3]))
        .set_io_capabilities(IoCapabilities::DisplayOnly)
        .set_passkey(Some(PASSKEY))
        .build();
    let mut ble_runner = stack.runner();
    let mut peripheral = stack.peripheral();
    let server = Server::new_with_config(GapConfig::Peripheral(PeripheralConfig {
        name: "Epersist",
        appearance: &appearance::UNKNOWN,
    }))
    .expect("GATT server");

    let ble_task = async {
        let mut adv = [0u8; 31];
        let n = AdStructure::encode_slice(
            &[
                AdStructure::Flags(LE_GENERAL_DISCOVERABLE | BR_EDR_NOT_SUPPORTED),
                // The NUS service UUID, little-endian, so phone apps filter for it.
                AdStructure::CompleteServiceUuids128(&[[
                    0x9E, 0xCA, 0xDC, 0x24, 0x0E, 0xE5, 0xA9, 0xE0, 0x93, 0xF3, 0xA3, 0xB5, 0x01,
                    0x00, 0x40, 0x6E,
                ]]),
            ],
            &mut adv[..],
        )
        .unwrap_or(0);
        let mut scan = [0u8; 31];
        let m = AdStructure::encode_slice(
            &[AdStructure::CompleteLocalName(b"Epersist")],
            &mut scan[..],
        )
        .unwrap_or(0);
        loop {
            let Ok(advertiser) = peripheral
                .advertise(
                    &Default::default(),
                    Advertisement::ConnectableScannableUndirected {
                        adv_data: &adv[..n],
                        scan_data: &scan[..m],
                    },
                )
                .await
            else {
                Timer::after(Duration::from_millis(100)).await;
                continue;
            };
            let Ok(conn) = advertiser.accept().await else {
                continue;
            };
            let Ok(conn) = conn.with_attribute_server(&server) else {
                continue;
            };
            critical_section::with(|cs| outbox.borrow_ref_mut(cs).clear());
            // Ask the phone to pair; until it has (with the passkey), the link may only STOP
            // and read.
            let _ = conn.raw().request_security();
            let mut lines = LineBuffer::<MAX_LINE>::default();
            loop {
                match select(conn.next(), Timer::after(Duration::from_millis(20))).await {
                    Either::First(GattConnectionEvent::Disconnected { .. }) => {
                        // The next phone starts without a stream until it sends `TELEM`.
                        critical_section::with(|cs| {
                            robot.borrow_ref_mut(cs).0.link_closed(Channel::Radio)
                        });
                        break;
                    }
                    Either::First(GattConnectionEvent::Gatt {
                        event: GattEvent::Write(w),
                    }) => {
                        if w.handle() == server.nus.rx.handle {
                            let paired =
                                conn.raw().security_level().is_ok_and(|l| l.authenticated());
                            let link = Link::Radio { paired };
                            w.with_data(|_, data| {
                                for &b in data {
                                    let mut reply = Reply::<MAX_REPLY>::default();
                                    match lines.push(b) {
                                        LineEvent::Pending => continue,
                                        LineEvent::Overflow => {
                                            let _ = protocol::ProtoError::TooLong
                                                .write_reply(&mut reply);
                                        }
                                        LineEvent::Line(line) => critical_section::with(|cs| {
                                            robot
                                                .borrow_ref_mut(cs)
                                                .0
                                                .handle_line(line, link, &mut reply)
                                        }),
                                    }
                                    queue(outbox, reply.as_str());
                                }
                            });
                        }
                        let _ = w.accept();
                    }
                    Either::First(_) => {}
                    Either::Second(()) => {}
                }
                // Each line goes with its `\n`, cut to the negotiated ATT MTU's payload (MTU − 3
                // bytes): a client concatenates notifications and splits at `\n`.
                let payload =
                    usize::from(conn.raw().att_mtu().saturating_sub(3)).clamp(1, MAX_REPLY);
                loop {
                    let next = critical_section::with(|cs| outbox.borrow_ref_mut(cs).pop_front());
                    let Some(line) = next else { break };
                    let Some(framed) = Framed::new(&line) else {
                        continue;
                    };
                    for piece in framed.chunks(payload) {
                        let Ok(chunk) = heapless::Vec::<u8, MAX_REPLY>::from_slice(piece) else {
                            continue;
                        };
                        let _ = server.nus.tx.notify(&conn, &chunk, false).await;
                    }
                }
            }
        }
    };

    let _ = join(ble_runner.run(), ble_task).await;
    // The futures above never end; if the BLE host fails, reset.
    esp_hal::system::software_reset()
}
