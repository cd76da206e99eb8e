//! The server's TLS identity from its PEM files, checked at start so that a certificate that
//! does not match its key is a start-up error naming the files.

use super::{ServerConfig, ServerError};

pub(super) fn read_pem(what: &str, path: &std::path::Path) -> Result<Vec<u8>, ServerError> {
    let pem = std::fs::read(path)
        .map_err(|e| ServerError::Config(format!("{what} {}: {e}", path.display())))?;
    if !pem.windows(11).any(|w| w == b"-----BEGIN ") {
        return Err(ServerError::Config(format!("{what} {}: not a PEM file", path.display())));
    }
    Ok(pem)
}

/// The TLS settings of `config`, or `None` for plaintext.
///
/// # Errors
/// A file that cannot be read, is not PEM, or a certificate that does not match its key.
pub(super) fn server_tls(
    config: &ServerConfig,
) -> Result<Option<tonic::transport::ServerTlsConfig>, ServerError> {
    use tonic::transport::{Certificate, Identity as TlsIdentity, ServerTlsConfig};
    let Some(files) = &config.tls else { return Ok(None) };
    let cert = read_pem("--tls-cert", &files.cert)?;
    let key = read_pem("--tls-key", &files.key)?;
    let mut tls = ServerTlsConfig::new().identity(TlsIdentity::from_pem(cert, key));
    if let Some(ca) = &files.client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read_pem("--client-ca", ca)?));
    }
    // Building it once here turns a certificate that does not match its key into a start-up
    // error naming the files, not a failure on the first connection.
    tonic::transport::Server::builder().tls_config(tls.clone()).map_err(|e| {
        ServerError::Config(format!(
            "TLS with --tls-cert {} and --tls-key {}: {e}",
            files.cert.display(),
            files.key.display()
        ))
    })?;
    Ok(Some(tls))
}
