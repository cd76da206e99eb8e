//! Certificates for local use (`hint-server certs`): a private CA, a server certificate for the
//! given host names and addresses, and optionally client certificates for mutual TLS, all as
//! PEM files (made with rcgen). For a real deployment use your organisation's CA; these are
//! for a lab, a test bench or trying TLS out.

use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose, date_time_ymd,
};

/// The files [`make`] wrote.
#[derive(Clone, Debug)]
pub struct CertFiles {
    /// The CA certificate clients trust (`ca.pem`).
    pub ca: PathBuf,
    /// The server's certificate (`server.pem`).
    pub server_cert: PathBuf,
    /// The server's key (`server-key.pem`).
    pub server_key: PathBuf,
    /// Per client name: its certificate and key (`client-NAME.pem`, `client-NAME-key.pem`).
    pub clients: Vec<(String, PathBuf, PathBuf)>,
}

fn err(what: &str, e: impl std::fmt::Display) -> String {
    format!("{what}: {e}")
}

fn validity(p: &mut CertificateParams) {
    p.not_before = date_time_ymd(2025, 1, 1);
    p.not_after = date_time_ymd(2035, 12, 31);
}

fn write(path: &Path, text: &str, secret: bool) -> Result<(), String> {
    std::fs::write(path, text).map_err(|e| err(&path.display().to_string(), e))?;
    if secret {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))
            .map_err(|e| err(&path.display().to_string(), e))?;
    }
    Ok(())
}

/// Writes a CA, a server certificate valid for `hosts` (DNS names or IP addresses) and a client
/// certificate per `clients` name into `out` (created; existing files are replaced only with
/// `force`).
///
/// # Errors
/// A message naming the file or name that failed.
pub fn make(
    out: &Path,
    hosts: &[String],
    clients: &[String],
    force: bool,
) -> Result<CertFiles, String> {
    if hosts.is_empty() {
        return Err("at least one --host is needed".into());
    }
    std::fs::create_dir_all(out).map_err(|e| err(&out.display().to_string(), e))?;
    let ca_path = out.join("ca.pem");
    if ca_path.exists() && !force {
        return Err(format!("{} exists; --force replaces it", ca_path.display()));
    }
    let mut ca = CertificateParams::new(Vec::new()).map_err(|e| err("CA", e))?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name.push(DnType::CommonName, "hint local CA");
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    validity(&mut ca);
    let ca_key = KeyPair::generate().map_err(|e| err("CA key", e))?;
    let ca_cert = ca.self_signed(&ca_key).map_err(|e| err("CA", e))?;
    write(&ca_path, &ca_cert.pem(), false)?;
    write(&out.join("ca-key.pem"), &ca_key.serialize_pem(), true)?;
    let issuer = Issuer::new(ca, ca_key);

    let leaf = |names: Vec<String>, cn: &str, usage: ExtendedKeyUsagePurpose| {
        let mut p = CertificateParams::new(names).map_err(|e| err(cn, e))?;
        p.distinguished_name.push(DnType::CommonName, cn);
        p.use_authority_key_identifier_extension = true;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = vec![usage];
        validity(&mut p);
        let key = KeyPair::generate().map_err(|e| err(cn, e))?;
        let cert = p.signed_by(&key, &issuer).map_err(|e| err(cn, e))?;
        Ok::<_, String>((cert.pem(), key.serialize_pem()))
    };
    let (cert, key) = leaf(hosts.to_vec(), &hosts[0], ExtendedKeyUsagePurpose::ServerAuth)?;
    let (server_cert, server_key) = (out.join("server.pem"), out.join("server-key.pem"));
    write(&server_cert, &cert, false)?;
    write(&server_key, &key, true)?;
    let mut made = Vec::new();
    for name in clients {
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        {
            return Err(format!("client name '{name}': use letters, digits, '-', '_' or '.'"));
        }
        let (cert, key) = leaf(vec![name.clone()], name, ExtendedKeyUsagePurpose::ClientAuth)?;
        let (c, k) =
            (out.join(format!("client-{name}.pem")), out.join(format!("client-{name}-key.pem")));
        write(&c, &cert, false)?;
        write(&k, &key, true)?;
        made.push((name.clone(), c, k));
    }
    Ok(CertFiles { ca: ca_path, server_cert, server_key, clients: made })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn makes_pem_files_and_refuses_to_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let hosts = vec!["localhost".to_string(), "127.0.0.1".to_string()];
        let f = make(dir.path(), &hosts, &["robot-1".into()], false).unwrap();
        for p in [&f.ca, &f.server_cert, &f.server_key, &f.clients[0].1, &f.clients[0].2] {
            let text = std::fs::read_to_string(p).unwrap();
            assert!(text.starts_with("-----BEGIN "), "{}", p.display());
        }
        let e = make(dir.path(), &hosts, &[], false).unwrap_err();
        assert!(e.contains("ca.pem") && e.contains("--force"), "{e}");
        make(dir.path(), &hosts, &[], true).unwrap();
        assert!(make(dir.path(), &hosts, &["a b".into()], true).unwrap_err().contains("a b"));
    }
}
