//! `--tls`: the certificate is made once and kept, a broken or half pair is refused without
//! being overwritten, and the page and the link are served over HTTPS and wss.

use std::sync::Arc;

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_rustls::TlsConnector;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, ServerName};
use tokio_rustls::rustls::{ClientConfig, RootCertStore};
use tokio_tungstenite::tungstenite::Message;

use epersist_serve::tls::{load_or_create, ring_provider};

fn dir(name: &str) -> std::path::PathBuf {
    let d = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn names() -> Vec<String> {
    vec!["localhost".into(), "127.0.0.1".into()]
}

#[test]
fn the_certificate_is_made_once_and_a_broken_pair_is_refused_untouched() {
    let d = dir("tls-files");
    assert!(
        load_or_create(&d, &names()).unwrap().1,
        "not made on first use"
    );
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(d.join("key.pem"))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(
            mode & 0o777,
            0o600,
            "the private key is readable by others: {mode:o}"
        );
    }
    let cert = std::fs::read(d.join("cert.pem")).unwrap();
    assert!(!load_or_create(&d, &names()).unwrap().1, "made again");
    assert_eq!(std::fs::read(d.join("cert.pem")).unwrap(), cert);
    // A corrupt certificate: an error naming it, and it stays as it was.
    std::fs::write(d.join("cert.pem"), b"not a certificate").unwrap();
    let e = format!("{:#}", load_or_create(&d, &names()).unwrap_err());
    assert!(e.contains("cert.pem"), "{e}");
    assert_eq!(
        std::fs::read(d.join("cert.pem")).unwrap(),
        b"not a certificate"
    );
    // Half a pair: refused, the half kept.
    std::fs::remove_file(d.join("cert.pem")).unwrap();
    let e = format!("{:#}", load_or_create(&d, &names()).unwrap_err());
    assert!(e.contains("key.pem") && e.contains("cert.pem"), "{e}");
    assert!(d.join("key.pem").exists());
}

#[tokio::test]
async fn the_page_and_the_link_are_served_over_https_and_wss() {
    let d = dir("tls-serve");
    let (config, _) = load_or_create(&d, &names()).unwrap();
    let setup = epersist_serve::policy::setup(None, &[]).unwrap();
    let options = epersist_serve::Options {
        limits: epersist_serve::Limits {
            handshake_timeout: std::time::Duration::from_millis(500),
            ..Default::default()
        },
        ..Default::default()
    };
    let running = epersist_serve::start(setup, 0, options).unwrap();
    let tcp = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = tcp.local_addr().unwrap();
    tokio::spawn(epersist_serve::serve_tls(tcp, config, running.state));
    // A client that never starts its handshake is closed after the handshake timeout.
    let mut silent = tokio::net::TcpStream::connect(addr).await.unwrap();
    let started = std::time::Instant::now();
    let mut byte = [0u8; 1];
    let ended =
        tokio::time::timeout(std::time::Duration::from_secs(3), silent.read(&mut byte)).await;
    assert!(
        matches!(ended, Ok(Ok(0) | Err(_))),
        "a silent TLS client was held: {ended:?}"
    );
    println!(
        "a silent TLS client was closed after {:?}",
        started.elapsed()
    );
    // A client that trusts exactly the made certificate.
    let mut roots = RootCertStore::empty();
    for c in CertificateDer::pem_file_iter(d.join("cert.pem")).unwrap() {
        roots.add(c.unwrap()).unwrap();
    }
    let client = ClientConfig::builder_with_provider(Arc::new(ring_provider()))
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    let connector = TlsConnector::from(Arc::new(client));
    let connect = || async {
        let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
        connector
            .connect(ServerName::try_from("localhost").unwrap(), tcp)
            .await
            .unwrap()
    };
    let mut https = connect().await;
    https
        .write_all(b"GET / HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut page = Vec::new();
    let _ = https.read_to_end(&mut page).await;
    let page = String::from_utf8_lossy(&page);
    assert!(page.starts_with("HTTP/1.1 200"), "{page}");
    assert!(page.contains("Epersist remote"));
    let (mut wss, _) = tokio_tungstenite::client_async("wss://localhost/link", connect().await)
        .await
        .unwrap();
    wss.send(Message::Text("PING\n".into())).await.unwrap();
    loop {
        match wss.next().await {
            Some(Ok(Message::Text(t))) if t.starts_with("T ") => {}
            Some(Ok(Message::Text(t))) => {
                assert_eq!(t.as_str(), "OK PONG\n");
                break;
            }
            other => panic!("{other:?}"),
        }
    }
}
