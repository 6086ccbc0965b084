//! Optional TLS (rustls through tonic): the server's certificate and key from
//! `[replay.auth] tls_cert / tls_key`; clients of `https://` endpoints trust the CA in
//! `tls_ca` (or `$LUNAR_GRASP_TLS_CA`). Plain `http://` endpoints stay unencrypted.

use std::path::Path;

use anyhow::{bail, Result};
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

use types::config::auth::AuthConfig;

fn read_pem(field: &str, path: &Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path)
        .map_err(|e| anyhow::anyhow!("replay.auth.{field} {}: {e}", path.display()))?;
    if !bytes.windows(11).any(|w| w == b"-----BEGIN ") {
        bail!("replay.auth.{field} {}: not a PEM file", path.display());
    }
    Ok(bytes)
}

/// The server's TLS settings, or `None` when `tls_cert` / `tls_key` are unset.
pub fn server_config(cfg: &AuthConfig) -> Result<Option<ServerTlsConfig>> {
    let (cert, key) = match (&cfg.tls_cert, &cfg.tls_key) {
        (Some(c), Some(k)) => (read_pem("tls_cert", c)?, read_pem("tls_key", k)?),
        (None, None) => return Ok(None),
        (Some(_), None) => bail!("replay.auth.tls_key must be set together with tls_cert"),
        (None, Some(_)) => bail!("replay.auth.tls_cert must be set together with tls_key"),
    };
    Ok(Some(
        ServerTlsConfig::new().identity(Identity::from_pem(cert, key)),
    ))
}

/// The client's TLS settings for `endpoint`: `None` for `http://`; for `https://` the CA
/// is required (no system roots are compiled in).
pub fn client_config(endpoint: &str, ca_pem: Option<&[u8]>) -> Result<Option<ClientTlsConfig>> {
    if !endpoint.starts_with("https://") {
        return Ok(None);
    }
    let Some(ca) = ca_pem else {
        bail!(
            "endpoint {endpoint} uses TLS: set replay.auth.tls_ca (or ${}) to the CA certificate \
             that signed the server's certificate",
            super::TLS_CA_ENV
        );
    };
    Ok(Some(
        ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca)),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn http_needs_nothing_https_needs_a_ca() {
        assert!(client_config("http://127.0.0.1:1", None).unwrap().is_none());
        let e = client_config("https://127.0.0.1:1", None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("tls_ca"), "{e}");
        assert!(
            client_config("https://127.0.0.1:1", Some(b"-----BEGIN CERTIFICATE-----"))
                .unwrap()
                .is_some()
        );
    }

    #[test]
    fn server_files_are_checked_and_named() {
        let dir = std::env::temp_dir().join(format!("lg_tls_unit_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, "not pem").unwrap();
        assert!(server_config(&AuthConfig::default()).unwrap().is_none());
        let cfg = AuthConfig {
            tls_cert: Some(junk.clone()),
            tls_key: Some(dir.join("missing.pem")),
            ..Default::default()
        };
        let e = server_config(&cfg).unwrap_err().to_string();
        assert!(
            e.contains("replay.auth.tls_cert") && e.contains("not a PEM"),
            "{e}"
        );
        let cfg = AuthConfig {
            tls_cert: Some(junk),
            ..Default::default()
        };
        assert!(server_config(&cfg)
            .unwrap_err()
            .to_string()
            .contains("tls_key"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
