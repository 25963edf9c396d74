//! `--tls`: HTTPS and `wss` from the laptop itself, with a self-signed certificate made on first
//! use (rcgen) and kept for the next runs, so a browser asked once to accept it keeps trusting
//! it. Web Bluetooth needs a secure context; this is one (after the browser's warning).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use tokio_rustls::rustls::ServerConfig;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};

/// Where the certificate lives by default: `$XDG_CONFIG_HOME/epersist/tls`, else
/// `~/.config/epersist/tls`, else `.epersist-tls` here.
pub fn default_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("XDG_CONFIG_HOME").filter(|d| !d.is_empty()) {
        return PathBuf::from(d).join("epersist/tls");
    }
    match std::env::var_os("HOME").filter(|d| !d.is_empty()) {
        Some(h) => PathBuf::from(h).join(".config/epersist/tls"),
        None => PathBuf::from(".epersist-tls"),
    }
}

/// The certificate and key in `dir` (`cert.pem`, `key.pem`), made for `names` (host names and
/// addresses) when neither exists; whether they were made now. A half-present or unreadable
/// pair is an error naming the file, and nothing is overwritten.
pub fn load_or_create(dir: &Path, names: &[String]) -> anyhow::Result<(ServerConfig, bool)> {
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    let created = match (cert.exists(), key.exists()) {
        (true, true) => false,
        (false, false) => {
            let made = rcgen::generate_simple_self_signed(names.to_vec())
                .context("making a self-signed certificate")?;
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            // Written as new files (the key owner-only from its creation): a pair another
            // server made meanwhile is refused, never replaced.
            let raced = |path: &Path, e: std::io::Error| {
                if e.kind() == std::io::ErrorKind::AlreadyExists {
                    anyhow::anyhow!(
                        "{} appeared while this server made its own (another epersist-serve starting at the same time?): start again to use that pair",
                        path.display()
                    )
                } else {
                    anyhow::Error::new(e).context(format!("writing {}", path.display()))
                }
            };
            epersist_checkpoint::atomic::write_new_private(
                &key,
                made.signing_key.serialize_pem().as_bytes(),
            )
            .map_err(|e| raced(&key, e))?;
            epersist_checkpoint::atomic::write_new_atomic(&cert, made.cert.pem().as_bytes())
                .map_err(|e| raced(&cert, e))?;
            true
        }
        (true, false) => bail!(
            "{} exists but {} does not: restore the key, or remove the certificate to make a new pair",
            cert.display(),
            key.display()
        ),
        (false, true) => bail!(
            "{} exists but {} does not: restore the certificate, or remove the key to make a new pair",
            key.display(),
            cert.display()
        ),
    };
    let certs = CertificateDer::pem_file_iter(&cert)
        .and_then(|i| i.collect::<Result<Vec<_>, _>>())
        .map_err(|e| anyhow::anyhow!("{}: not a PEM certificate ({e})", cert.display()))?;
    if certs.is_empty() {
        bail!("{}: holds no certificate", cert.display());
    }
    let private = PrivateKeyDer::from_pem_file(&key)
        .map_err(|e| anyhow::anyhow!("{}: not a PEM private key ({e})", key.display()))?;
    let provider = Arc::new(ring_provider());
    let config = ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .context("TLS protocol versions")?
        .with_no_client_auth()
        .with_single_cert(certs, private)
        .with_context(|| {
            format!(
                "{} and {} do not form a pair",
                cert.display(),
                key.display()
            )
        })?;
    Ok((config, created))
}

/// rustls's ring provider: deprecated for lacking post-quantum key exchange, kept because the
/// alternative (aws-lc-rs) needs cmake and a C toolchain to build, and this is a self-signed
/// certificate for a development server on a local network.
#[allow(deprecated)]
pub fn ring_provider() -> tokio_rustls::rustls::crypto::CryptoProvider {
    tokio_rustls::rustls::crypto::ring::default_provider()
}
