//! `epersist-serve`: the live simulator and web remote (see the guide's web remote chapter, docs/src/web-remote.md).

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

/// The firmware's robot on the rapier simulator, driven from a browser.
#[derive(Debug, Parser)]
#[command(name = "epersist-serve", version)]
struct Cli {
    #[command(subcommand)]
    what: Option<What>,
    /// Address to listen on; anything but loopback is reachable from other machines.
    #[arg(long, default_value_t = IpAddr::V4(Ipv4Addr::LOCALHOST))]
    bind: IpAddr,
    /// Port to listen on.
    #[arg(long, default_value_t = 8080)]
    port: u16,
    /// A checkpoint or a source `epersist export` wrote (default: the policy embedded in the
    /// firmware build).
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Seed of the simulated robot's episode (its randomised parameters and noise).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Change the simulated robot, e.g. `--set sim.robot.body_com_height=0.06` (repeatable;
    /// `sim.robot.`, `sim.imu.` and `sim.latency_ticks` keys). The firmware keeps the loop it
    /// was made for.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Serve HTTPS and wss with a self-signed certificate, made on first use and kept in
    /// `--tls-dir` (a secure context, which Web Bluetooth needs).
    #[arg(long)]
    tls: bool,
    /// Where the certificate is kept (default: ~/.config/epersist/tls).
    #[arg(long, requires = "tls")]
    tls_dir: Option<PathBuf>,
    /// Another name or address the certificate should be valid for, e.g. the laptop's LAN
    /// address (repeatable; used when the certificate is made).
    #[arg(long = "tls-name", requires = "tls")]
    tls_names: Vec<String>,
    /// Another origin whose pages may open the WebSockets, `scheme://host[:port]` (repeatable;
    /// by default only pages this server served, opened by address or `localhost`).
    #[arg(long = "allow-origin", value_name = "ORIGIN")]
    allow_origins: Vec<String>,
    /// Connections open at once; more are closed as soon as they arrive.
    #[arg(long, default_value_t = epersist_serve::Limits::default().max_connections)]
    max_connections: usize,
    /// Seconds a request's headers may take to arrive.
    #[arg(long, value_name = "SECONDS", default_value_t = epersist_serve::Limits::default().header_timeout.as_secs_f64())]
    header_timeout: f64,
    /// Seconds a connection may send nothing (WebSockets are pinged, which browsers answer).
    #[arg(long, value_name = "SECONDS", default_value_t = epersist_serve::Limits::default().idle_timeout.as_secs_f64())]
    idle_timeout: f64,
    /// Seconds a TLS handshake may take (`--tls`).
    #[arg(long, value_name = "SECONDS", default_value_t = epersist_serve::Limits::default().handshake_timeout.as_secs_f64())]
    handshake_timeout: f64,
}

/// `seconds` as a duration, refused (naming `flag`) when not a finite positive number.
fn seconds(flag: &str, seconds: f64) -> anyhow::Result<std::time::Duration> {
    std::time::Duration::try_from_secs_f64(seconds)
        .ok()
        .filter(|d| !d.is_zero())
        .ok_or_else(|| {
            anyhow::anyhow!("{flag} must be a positive number of seconds, not {seconds}")
        })
}

#[derive(Debug, Subcommand)]
enum What {
    /// Write the web app as static files, for any HTTPS host (Web Bluetooth needs one).
    Web {
        /// Directory to write into (created if missing).
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// The file `epersist-serve web` leaves in its `--out`, so that a later run replaces the app's
/// files there and nowhere else.
const WEB_MARKER: &str = ".epersist-web";
const WEB_MARKER_TEXT: &str =
    "written by `epersist-serve web`: a later run may replace the web app's files here\n";

fn run(cli: Cli) -> anyhow::Result<()> {
    if let Some(What::Web { out }) = cli.what {
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        // A directory this command wrote before holds its marker: its files are ours to
        // replace. Anywhere else, a file of the app's names is the user's (a site's index.html).
        let marker = out.join(WEB_MARKER);
        if !marker.is_file() {
            for (name, _) in epersist_serve::web_files() {
                let p = out.join(name);
                if p.symlink_metadata().is_ok() {
                    anyhow::bail!(
                        "{} exists and no {WEB_MARKER} beside it says `epersist-serve web` wrote it (an epersist-serve from before the marker leaves none): remove it or pick another --out",
                        p.display()
                    );
                }
            }
        }
        epersist_checkpoint::atomic::write_atomic(&marker, WEB_MARKER_TEXT.as_bytes())
            .with_context(|| format!("writing {}", marker.display()))?;
        for (name, body) in epersist_serve::web_files() {
            let p = out.join(name);
            epersist_checkpoint::atomic::write_atomic(&p, body.as_bytes())
                .with_context(|| format!("writing {}", p.display()))?;
        }
        println!("wrote the web app to {}", out.display());
        return Ok(());
    }
    let options = epersist_serve::Options {
        key: epersist_serve::ControlKey::random(),
        origins: epersist_serve::OriginPolicy::new(&cli.allow_origins)?,
        limits: epersist_serve::Limits {
            max_connections: cli.max_connections,
            header_timeout: seconds("--header-timeout", cli.header_timeout)?,
            idle_timeout: seconds("--idle-timeout", cli.idle_timeout)?,
            handshake_timeout: seconds("--handshake-timeout", cli.handshake_timeout)?,
        },
    };
    options.limits.validate()?;
    let setup = epersist_serve::policy::setup(cli.policy.as_deref(), &cli.sets)?;
    let description = setup.description.clone();
    let addr = SocketAddr::new(cli.bind, cli.port);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .with_context(|| format!("listening on {addr}"))?;
        // `--port 0` asks the system for a free port: the address to open is the one bound.
        let addr = listener
            .local_addr()
            .with_context(|| format!("reading the address bound for {addr}"))?;
        let tls = if cli.tls {
            let dir = cli
                .tls_dir
                .clone()
                .unwrap_or_else(epersist_serve::tls::default_dir);
            let mut names = vec!["localhost".to_string(), "127.0.0.1".to_string()];
            if !cli.bind.is_unspecified() {
                names.push(cli.bind.to_string());
            }
            names.extend(cli.tls_names.iter().cloned());
            let (config, created) = epersist_serve::tls::load_or_create(&dir, &names)?;
            println!(
                "TLS certificate {} {}",
                dir.join("cert.pem").display(),
                if created {
                    "made now (self-signed): the browser asks once to accept it"
                } else {
                    "(kept from an earlier run)"
                }
            );
            Some(config)
        } else {
            None
        };
        let running = epersist_serve::start(setup, cli.seed, options)?;
        println!(
            "simulating the robot with {description} (seed {})",
            cli.seed
        );
        let scheme = if tls.is_some() { "https" } else { "http" };
        // The key is the right to drive: it goes to the user at this console only.
        println!(
            "open {scheme}://{addr}/?key={} to drive (without the key a page watches and may STOP)",
            running.state.key().expose()
        );
        if !cli.bind.is_loopback() {
            println!(
                "note: listening on {} — reachable from other machines on this network{}",
                cli.bind,
                if tls.is_some() {
                    ""
                } else {
                    ", without encryption"
                }
            );
        }
        match tls {
            Some(config) => epersist_serve::serve_tls(listener, config, running.state).await,
            None => epersist_serve::serve(listener, running.state).await,
        }
        .context("serving")
    })
}
