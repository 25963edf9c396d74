//! The web app in a real headless Chromium at a phone's size (390 × 844), driven over the
//! DevTools protocol: it loads from a running server by the address the server prints (with
//! its control key), connects to its simulator by itself, fits the screen without sideways
//! scrolling, drives, presses START, pushes the joystick forward, and the telemetry plot fills
//! while the simulated robot's true speed turns positive; then a path drawn with the mouse on
//! the top view is driven to its end, the estimated and true poses drawn over it. Screenshots
//! are written under the target directory. Without Chromium (Debian's `chromium`; `CHROMIUM`
//! names another binary) it prints a skip line.

mod common;

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine;
use common::server;
use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream, connect_async};

type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

fn chromium() -> Option<String> {
    if let Ok(c) = std::env::var("CHROMIUM") {
        return Some(c);
    }
    ["chromium", "chromium-browser", "google-chrome"]
        .into_iter()
        .find(|c| {
            Command::new(c)
                .arg("--version")
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success())
        })
        .map(str::to_string)
}

/// Chromium with remote debugging on a free port; its browser-level DevTools WebSocket URL.
fn launch(binary: &str, profile: &std::path::Path) -> (Child, String) {
    let mut child = Command::new(binary)
        .args([
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--window-size=500,900",
            "--remote-debugging-port=0",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg("about:blank")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("starting chromium");
    let stderr = child.stderr.take().unwrap();
    let url = BufReader::new(stderr)
        .lines()
        .map_while(Result::ok)
        .find_map(|l| {
            l.split_once("DevTools listening on ")
                .map(|(_, u)| u.trim().to_string())
        })
        .expect("chromium printed no DevTools URL");
    (child, url)
}

/// A DevTools session on one page.
struct Cdp {
    ws: Ws,
    session: String,
    next: u64,
}

impl Cdp {
    async fn call_in(&mut self, session: Option<&str>, method: &str, params: Value) -> Value {
        self.next += 1;
        let id = self.next;
        let mut msg = json!({ "id": id, "method": method, "params": params });
        if let Some(s) = session {
            msg["sessionId"] = json!(s);
        }
        self.ws
            .send(Message::Text(msg.to_string().into()))
            .await
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let m = tokio::time::timeout(left, self.ws.next())
                .await
                .unwrap_or_else(|_| panic!("{method}: no answer"))
                .unwrap()
                .unwrap();
            if let Message::Text(t) = m {
                let v: Value = serde_json::from_str(&t).unwrap();
                if v["id"] == id {
                    assert!(v.get("error").is_none(), "{method}: {v}");
                    return v["result"].clone();
                }
            }
        }
    }

    async fn call(&mut self, method: &str, params: Value) -> Value {
        let s = self.session.clone();
        self.call_in(Some(&s), method, params).await
    }

    /// Evaluates `js` in the page and returns its value.
    async fn eval(&mut self, js: &str) -> Value {
        let r = self
            .call(
                "Runtime.evaluate",
                json!({ "expression": js, "returnByValue": true, "awaitPromise": true }),
            )
            .await;
        assert!(r.get("exceptionDetails").is_none(), "{js}: {r}");
        r["result"]["value"].clone()
    }

    /// A left-button mouse event of `kind` (`mousePressed`, `mouseMoved` with the button held,
    /// `mouseReleased`) at (`x`, `y`) in CSS pixels.
    async fn mouse(&mut self, kind: &str, x: f64, y: f64) {
        let held = u8::from(kind != "mouseReleased");
        self.call(
            "Input.dispatchMouseEvent",
            json!({ "type": kind, "x": x, "y": y, "button": "left", "buttons": held, "clickCount": 1 }),
        )
        .await;
    }

    /// A screenshot of the page written as `name` under the target directory; its path.
    async fn screenshot(&mut self, name: &str) -> std::path::PathBuf {
        let shot = self
            .call("Page.captureScreenshot", json!({ "format": "png" }))
            .await;
        let png = base64::engine::general_purpose::STANDARD
            .decode(shot["data"].as_str().unwrap())
            .unwrap();
        let path = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
        std::fs::write(&path, &png).unwrap();
        path
    }
}

/// The simulated robot's true forward speed, from the simulator channel.
async fn true_speed(addr: SocketAddr) -> f64 {
    let (mut sim, _) = connect_async(format!("ws://{addr}/sim")).await.unwrap();
    loop {
        if let Some(Ok(Message::Text(t))) = sim.next().await {
            let v: Value = serde_json::from_str(&t).unwrap();
            if v["t"].as_f64().unwrap_or(0.0) > 0.0 {
                return v["speed_mps"].as_f64().unwrap();
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_drives_the_simulated_robot_forward() {
    let Some(binary) = chromium() else {
        println!("skipped: no Chromium found (apt-get install chromium, or set CHROMIUM)");
        return;
    };
    let s = server().await;
    let addr = s.addr;
    let profile = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("chromium-profile");
    let _ = std::fs::remove_dir_all(&profile);
    let (mut child, url) = launch(&binary, &profile);
    let (ws, _) = connect_async(url.as_str()).await.unwrap();
    let mut cdp = Cdp {
        ws,
        session: String::new(),
        next: 0,
    };
    let target = cdp
        .call_in(None, "Target.createTarget", json!({ "url": "about:blank" }))
        .await;
    let attached = cdp
        .call_in(
            None,
            "Target.attachToTarget",
            json!({ "targetId": target["targetId"], "flatten": true }),
        )
        .await;
    cdp.session = attached["sessionId"].as_str().unwrap().to_string();
    cdp.call("Page.enable", json!({})).await;
    // A phone's screen (the window's size is the desktop's minimum, wider than a phone).
    cdp.call(
        "Emulation.setDeviceMetricsOverride",
        json!({ "width": 390, "height": 844, "deviceScaleFactor": 3, "mobile": true }),
    )
    .await;
    cdp.call(
        "Page.navigate",
        json!({ "url": format!("http://{addr}/?key={}", s.key) }),
    )
    .await;
    // Connected once the status line says so.
    let deadline = Instant::now() + Duration::from_secs(10);
    while cdp
        .eval("document.readyState === 'complete' && document.getElementById('link').textContent")
        .await
        != json!("connected: simulator")
    {
        assert!(
            Instant::now() < deadline,
            "the page did not connect by itself"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // A phone's width, no sideways scrolling; the page's own link drives.
    let (width, scroll) = (
        cdp.eval("window.innerWidth").await,
        cdp.eval("document.documentElement.scrollWidth").await,
    );
    println!("viewport {width} px, content {scroll} px wide");
    assert!(
        width.as_u64().unwrap() <= 420,
        "not a phone's width: {width}"
    );
    assert!(
        scroll.as_u64() <= width.as_u64(),
        "the page scrolls sideways: {scroll} px of content in {width} px"
    );
    let deadline = Instant::now() + Duration::from_secs(5);
    while cdp
        .eval("document.getElementById('sim-info').dataset.driving")
        .await
        != json!("true")
    {
        assert!(
            Instant::now() < deadline,
            "the page with the key does not drive"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Telemetry at 50 Hz; let the firmware zero its gyro and arm while the simulator holds it.
    cdp.eval("document.getElementById('telem').value = '50'; document.getElementById('telem').dispatchEvent(new Event('change')); true")
        .await;
    tokio::time::sleep(Duration::from_millis(2500)).await;
    cdp.eval("document.getElementById('mode-rl').click(); document.getElementById('start').click(); true")
        .await;
    let before = cdp.eval("series[0].length").await.as_u64().unwrap();
    // Press the joystick forward with the mouse, halfway up from its centre, and hold it.
    let rect = cdp
        .eval("(() => { const b = document.getElementById('joystick').getBoundingClientRect(); return [b.x + b.width / 2, b.y + b.height / 4]; })()")
        .await;
    let (x, y) = (rect[0].as_f64().unwrap(), rect[1].as_f64().unwrap());
    cdp.mouse("mousePressed", x, y).await;
    tokio::time::sleep(Duration::from_secs(4)).await;
    let speed = true_speed(addr).await;
    let after = cdp.eval("series[0].length").await.as_u64().unwrap();
    let state = cdp
        .eval("document.getElementById('status').textContent")
        .await;
    let path = cdp.screenshot("epersist-remote.png").await;
    println!(
        "plot points {before} → {after}, state {state}, true speed {speed:.3} m/s; screenshot {}",
        path.display()
    );
    cdp.mouse("mouseReleased", x, y).await;
    assert!(
        after > before + 100,
        "the plot did not update: {before} → {after}"
    );
    assert_eq!(state, json!("RUN"));
    assert!(speed > 0.02, "the robot did not drive forward: {speed} m/s");

    // Draw a path with the mouse on the top view: 0.4 m ahead of the robot, then 0.3 m to its
    // left, and drive it; the page keeps the link alive and shows it done.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let corner = |ahead: f64, left: f64| {
        format!(
            "(() => {{ const c = document.getElementById('top'), b = c.getBoundingClientRect(), s = b.width / TOP_METRES; return [b.x + b.width / 2 - {left} * s, b.y + b.height / 2 - {ahead} * s]; }})()"
        )
    };
    let mut points = Vec::new();
    for k in 0..=8 {
        points.push(cdp.eval(&corner(0.05 * f64::from(k), 0.0)).await);
    }
    for k in 1..=6 {
        points.push(cdp.eval(&corner(0.4, 0.05 * f64::from(k))).await);
    }
    let at = |p: &Value| (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
    for (i, p) in points.iter().enumerate() {
        let (px, py) = at(p);
        let kind = if i == 0 { "mousePressed" } else { "mouseMoved" };
        cdp.mouse(kind, px, py).await;
    }
    let (px, py) = at(points.last().unwrap());
    cdp.mouse("mouseReleased", px, py).await;
    let waypoints = cdp.eval("JSON.stringify(waypoints())").await;
    println!("drawn waypoints {waypoints}");
    cdp.eval("document.getElementById('path-send').click(); true")
        .await;
    let deadline = Instant::now() + Duration::from_secs(40);
    let mut path_state = json!(null);
    while Instant::now() < deadline {
        path_state = cdp
            .eval("document.getElementById('path-info').dataset.state || ''")
            .await;
        if path_state == json!("done") {
            break;
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    let (estimated, truth) = (
        cdp.eval("estTrail.length").await,
        cdp.eval("trueTrail.length").await,
    );
    let end = cdp
        .eval("trueTrail.length ? trueTrail[trueTrail.length - 1] : null")
        .await;
    let info = cdp
        .eval("document.getElementById('path-info').textContent")
        .await;
    let path = cdp.screenshot("epersist-path.png").await;
    println!(
        "path: {info}; {estimated} estimated and {truth} true points, true end {end}; screenshot {}",
        path.display()
    );
    let _ = child.kill();
    let _ = child.wait();
    assert_eq!(path_state, json!("done"), "{info}");
    assert!(
        estimated.as_u64().unwrap() > 50 && truth.as_u64().unwrap() > 50,
        "the poses were not drawn: {estimated} estimated, {truth} true"
    );
    // The true end is near the drawn path's end (0.4, 0.3).
    let (ex, ey) = (end[0].as_f64().unwrap(), end[1].as_f64().unwrap());
    assert!(
        (ex - 0.4).hypot(ey - 0.3) < 0.15,
        "the robot ended at ({ex:.3}, {ey:.3})"
    );
}
