//! L298N dual H-bridge over embedded-hal 1.0 PWM (`SetDutyCycle`) and pins (`OutputPin`), in the
//! two wirings that give the simulator's two drive modes ([`DriveMode`]):
//!
//! - [`BrakeBridge`]: PWM on IN1 or IN2 (the other low), ENA jumpered high (the module's
//!   default jumper). In the off-phase both inputs are low, the low-side switches short the
//!   motor and it brakes: the average terminal voltage is duty × supply.
//! - [`CoastBridge`]: PWM on ENA, direction on IN1/IN2. In the off-phase the bridge is open and
//!   the motor coasts.

use embedded_hal::digital::OutputPin;
use embedded_hal::pwm::SetDutyCycle;

use crate::actuation::{Direction, DriveMode, MotorCommand};

/// A bridge error: from a PWM channel or a pin.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BridgeError<P, O> {
    /// A PWM channel refused.
    Pwm(P),
    /// A direction or enable pin refused.
    Pin(O),
}

/// One motor channel of the bridge.
pub trait Bridge {
    /// What can go wrong.
    type Error;
    /// Drives the motor at `cmd`.
    fn apply(&mut self, cmd: MotorCommand) -> Result<(), Self::Error>;
    /// The drive mode this wiring gives.
    fn mode(&self) -> DriveMode;
}

fn counts(duty: f32, max: u16) -> u16 {
    let d = if duty.is_finite() {
        duty.clamp(0.0, 1.0)
    } else {
        0.0
    };
    (d * f32::from(max) + 0.5) as u16
}

/// PWM on the inputs, enable high: brake mode.
#[derive(Debug)]
pub struct BrakeBridge<A, B> {
    in1: A,
    in2: B,
}

impl<A: SetDutyCycle, B: SetDutyCycle<Error = A::Error>> BrakeBridge<A, B> {
    /// A channel with PWM outputs on IN1 and IN2; starts braked (both low).
    pub fn new(mut in1: A, mut in2: B) -> Result<Self, A::Error> {
        in1.set_duty_cycle_fully_off()?;
        in2.set_duty_cycle_fully_off()?;
        Ok(Self { in1, in2 })
    }

    /// Gives the outputs back.
    pub fn release(self) -> (A, B) {
        (self.in1, self.in2)
    }
}

impl<A: SetDutyCycle, B: SetDutyCycle<Error = A::Error>> Bridge for BrakeBridge<A, B> {
    type Error = A::Error;
    fn apply(&mut self, cmd: MotorCommand) -> Result<(), A::Error> {
        // The idle input goes low first, so both inputs are never driven at once.
        match cmd.direction {
            Direction::Forward => {
                self.in2.set_duty_cycle_fully_off()?;
                let c = counts(cmd.duty, self.in1.max_duty_cycle());
                self.in1.set_duty_cycle(c)
            }
            Direction::Reverse => {
                self.in1.set_duty_cycle_fully_off()?;
                let c = counts(cmd.duty, self.in2.max_duty_cycle());
                self.in2.set_duty_cycle(c)
            }
        }
    }
    fn mode(&self) -> DriveMode {
        DriveMode::Brake
    }
}

/// PWM on the enable, direction on the inputs: coast mode.
#[derive(Debug)]
pub struct CoastBridge<P, O> {
    en: P,
    in1: O,
    in2: O,
}

impl<P: SetDutyCycle, O: OutputPin> CoastBridge<P, O> {
    /// A channel with PWM on ENA and IN1/IN2 on pins; starts off (enable at 0).
    pub fn new(mut en: P, in1: O, in2: O) -> Result<Self, BridgeError<P::Error, O::Error>> {
        en.set_duty_cycle_fully_off().map_err(BridgeError::Pwm)?;
        Ok(Self { en, in1, in2 })
    }

    /// Gives the outputs back.
    pub fn release(self) -> (P, O, O) {
        (self.en, self.in1, self.in2)
    }
}

impl<P: SetDutyCycle, O: OutputPin> Bridge for CoastBridge<P, O> {
    type Error = BridgeError<P::Error, O::Error>;
    fn apply(&mut self, cmd: MotorCommand) -> Result<(), Self::Error> {
        // Enable off while the direction changes, so the bridge never shorts mid-switch.
        self.en
            .set_duty_cycle_fully_off()
            .map_err(BridgeError::Pwm)?;
        let (a, b) = match cmd.direction {
            Direction::Forward => (true, false),
            Direction::Reverse => (false, true),
        };
        self.in1.set_state(a.into()).map_err(BridgeError::Pin)?;
        self.in2.set_state(b.into()).map_err(BridgeError::Pin)?;
        let c = counts(cmd.duty, self.en.max_duty_cycle());
        self.en.set_duty_cycle(c).map_err(BridgeError::Pwm)
    }
    fn mode(&self) -> DriveMode {
        DriveMode::Coast
    }
}

/// Both channels of the L298N.
#[derive(Debug)]
pub struct L298n<L, R> {
    /// Left motor (OUT1/OUT2).
    pub left: L,
    /// Right motor (OUT3/OUT4).
    pub right: R,
}

impl<L: Bridge, R: Bridge<Error = L::Error>> L298n<L, R> {
    /// Drives both motors.
    pub fn drive(&mut self, left: MotorCommand, right: MotorCommand) -> Result<(), L::Error> {
        self.left.apply(left)?;
        self.right.apply(right)
    }

    /// Both motors off (braked or coasting, per wiring).
    pub fn off(&mut self) -> Result<(), L::Error> {
        self.drive(MotorCommand::OFF, MotorCommand::OFF)
    }
}

#[cfg(test)]
mod tests {
    extern crate std;

    use super::*;
    use embedded_hal_mock::eh1::MockError;
    use embedded_hal_mock::eh1::digital::{Mock as Pin, State as S, Transaction as PT};
    use embedded_hal_mock::eh1::pwm::{Mock as Pwm, Transaction as T};

    fn cmd(duty: f32, direction: Direction) -> MotorCommand {
        MotorCommand { duty, direction }
    }

    #[test]
    fn brake_wiring_puts_pwm_on_the_input_for_the_direction() {
        // new: both off; forward 25 %: IN2 off, IN1 250/1000; reverse 100 %: IN1 off, IN2 1000.
        let a = [
            T::set_duty_cycle(0),
            T::max_duty_cycle(1000),
            T::set_duty_cycle(250),
            T::set_duty_cycle(0),
        ];
        let b = [
            T::set_duty_cycle(0),
            T::set_duty_cycle(0),
            T::max_duty_cycle(1000),
            T::set_duty_cycle(1000),
        ];
        let (mut ma, mut mb) = (Pwm::new(&a), Pwm::new(&b));
        let mut br = BrakeBridge::new(ma.clone(), mb.clone()).unwrap();
        assert_eq!(br.mode(), DriveMode::Brake);
        br.apply(cmd(0.25, Direction::Forward)).unwrap();
        br.apply(cmd(1.0, Direction::Reverse)).unwrap();
        ma.done();
        mb.done();
    }

    #[test]
    fn coast_wiring_sets_direction_with_the_enable_off_then_pwm_on_enable() {
        let en = [
            T::set_duty_cycle(0),
            T::set_duty_cycle(0),
            T::max_duty_cycle(255),
            T::set_duty_cycle(128),
        ];
        let in1 = [PT::set(S::Low)];
        let in2 = [PT::set(S::High)];
        let (mut me, mut m1, mut m2) = (Pwm::new(&en), Pin::new(&in1), Pin::new(&in2));
        let mut br = CoastBridge::new(me.clone(), m1.clone(), m2.clone()).unwrap();
        assert_eq!(br.mode(), DriveMode::Coast);
        br.apply(cmd(0.5, Direction::Reverse)).unwrap();
        me.done();
        m1.done();
        m2.done();
    }

    #[test]
    fn pwm_errors_come_back_and_bad_duties_are_off() {
        let a = [T::set_duty_cycle(0).with_error(MockError::Io(std::io::ErrorKind::Other))];
        let mut ma = Pwm::new(&a);
        let b: [T; 0] = [];
        let mut mb = Pwm::new(&b);
        assert!(BrakeBridge::new(ma.clone(), mb.clone()).is_err());
        ma.done();
        mb.done();
        assert_eq!(counts(f32::NAN, 1000), 0);
        assert_eq!(counts(2.0, 1000), 1000);
    }
}
