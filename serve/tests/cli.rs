//! The `epersist-serve` binary as a user starts it.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

/// Kills the server when the test ends, passed or failed.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn port_0_prints_the_port_the_system_gave_and_it_answers() {
    let mut child = Child(
        Command::new(env!("CARGO_BIN_EXE_epersist-serve"))
            .args(["--port", "0"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let out = child.0.stdout.take().unwrap();
    let url = BufReader::new(out)
        .lines()
        .map(Result::unwrap)
        .find_map(|l| l.strip_prefix("open http://").map(str::to_owned))
        .expect("the server prints the address to open");
    let addr: std::net::SocketAddr = url.trim_end_matches('/').parse().unwrap();
    assert_ne!(addr.port(), 0, "{url}");
    std::net::TcpStream::connect(addr).expect("the printed address accepts connections");
}
