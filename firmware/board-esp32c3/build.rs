//! The BLE passkey, set per device at build time and never committed: `EPERSIST_BLE_PASSKEY`
//! (six digits); unset, a random one is drawn and printed. A phone pairs with it (LE Secure
//! Connections, passkey entry) before any command that moves the motors or changes gains is
//! accepted over BLE.

use std::io::Read;

fn fail(why: &str) -> ! {
    eprintln!("error: EPERSIST_BLE_PASSKEY: {why}");
    std::process::exit(1);
}

fn main() {
    println!("cargo:rerun-if-env-changed=EPERSIST_BLE_PASSKEY");
    let passkey = match std::env::var("EPERSIST_BLE_PASSKEY") {
        Ok(s) if !s.is_empty() => {
            if s.len() != 6 || !s.bytes().all(|b| b.is_ascii_digit()) {
                fail("must be exactly six digits, e.g. EPERSIST_BLE_PASSKEY=493817");
            }
            s.parse::<u32>().unwrap_or_else(|_| fail("not a number"))
        }
        _ => {
            let mut bytes = [0u8; 4];
            std::fs::File::open("/dev/urandom")
                .and_then(|mut f| f.read_exact(&mut bytes))
                .unwrap_or_else(|e| {
                    fail(&format!(
                        "no passkey given and none could be drawn ({e}); set one"
                    ))
                });
            let key = u32::from_le_bytes(bytes) % 1_000_000;
            println!(
                "cargo:warning=BLE passkey of this build: {key:06} (set EPERSIST_BLE_PASSKEY to choose one)"
            );
            key
        }
    };
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR").expect("set by cargo"))
        .join("passkey.rs");
    std::fs::write(
        &out,
        format!("/// The BLE pairing passkey of this build.\nconst PASSKEY: u32 = {passkey};\n"),
    )
    .unwrap_or_else(|e| fail(&format!("{}: {e}", out.display())));
}
