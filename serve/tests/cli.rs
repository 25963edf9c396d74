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
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let out = child.0.stdout.take().unwrap();
    let url = BufReader::new(out)
        .lines()
        .map(Result::unwrap)
        .find_map(|l| l.strip_prefix("open http://").map(str::to_owned));
    let Some(url) = url else {
        // Its output ended without the address: it stopped, and says why on stderr.
        let mut why = String::new();
        std::io::Read::read_to_string(&mut child.0.stderr.take().unwrap(), &mut why).unwrap();
        panic!("the server printed no address to open: {why}");
    };
    // `ADDR/?key=KEY to drive …`: the address, and the control key for the user alone.
    let (addr, rest) = url.split_once('/').unwrap();
    let addr: std::net::SocketAddr = addr.parse().unwrap();
    assert_ne!(addr.port(), 0, "{url}");
    let key = rest
        .strip_prefix("?key=")
        .and_then(|r| r.split_whitespace().next())
        .unwrap_or_else(|| panic!("no control key in {url}"));
    assert!(
        key.len() == 32 && key.bytes().all(|b| b.is_ascii_hexdigit()),
        "{key}"
    );
    std::net::TcpStream::connect(addr).expect("the printed address accepts connections");
}

#[test]
fn web_replaces_its_own_files_and_never_a_sites() {
    let dir = std::env::temp_dir().join(format!("epersist-web-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let web = |out: &std::path::Path| {
        Command::new(env!("CARGO_BIN_EXE_epersist-serve"))
            .arg("web")
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    // Twice into one directory: the second run replaces what the first wrote.
    let ours = dir.join("app");
    for _ in 0..2 {
        let o = web(&ours);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert!(
        std::fs::read_to_string(ours.join("index.html"))
            .unwrap()
            .contains("<html")
    );
    // A site's own page is kept.
    let site = dir.join("site");
    std::fs::create_dir_all(&site).unwrap();
    std::fs::write(site.join("index.html"), "my site").unwrap();
    let o = web(&site);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("index.html") && e.contains("says `epersist-serve web` wrote it"),
        "{e}"
    );
    assert_eq!(
        std::fs::read_to_string(site.join("index.html")).unwrap(),
        "my site"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_limits_and_origins_are_refused_by_name_before_serving() {
    for (args, named) in [
        (&["--idle-timeout", "0"][..], "--idle-timeout"),
        (&["--header-timeout", "nan"][..], "--header-timeout"),
        (&["--handshake-timeout=-1"][..], "--handshake-timeout"),
        (&["--max-connections", "0"][..], "--max-connections"),
        (&["--allow-origin", "robot.example"][..], "--allow-origin"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_epersist-serve"))
            .args(["--port", "0"])
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} was accepted");
        assert!(err.contains(named), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
}
