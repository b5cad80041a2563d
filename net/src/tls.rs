//! TLS with mutual authentication for a deployment (`dscp-acl --tls`): a certificate authority
//! made for the run and one certificate and key per process, signed by it (rcgen; no
//! hand-made crypto), and the Zenoh settings that use them (`transport.link.tls`): the
//! router listens on `tls/` endpoints and requires a client certificate of this authority
//! (`enable_mtls`), every client connects with its own. User/password and the ACL stay on
//! top: TLS authenticates the process and encrypts the link, the ACL limits what it may say.

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair,
    KeyUsagePurpose,
};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// A certificate authority: its certificate and key (kept to sign more processes).
/// `dscp-acl --tls` names it `authority_name(run)`.
pub struct Authority {
    cert: rcgen::Certificate,
    key: KeyPair,
}

/// Validity of a certificate, in days from now (negative: already expired, for tests).
#[derive(Clone, Copy, Debug)]
pub struct Validity {
    pub from_days: i64,
    pub to_days: i64,
}

impl Default for Validity {
    fn default() -> Self {
        Validity {
            from_days: -1,
            to_days: 365,
        }
    }
}

fn err(e: rcgen::Error) -> String {
    format!("certificate generation: {e}")
}

fn dates(p: &mut CertificateParams, v: Validity) {
    let now = time::OffsetDateTime::now_utc();
    p.not_before = now + time::Duration::days(v.from_days);
    p.not_after = now + time::Duration::days(v.to_days);
}

impl Authority {
    /// A new authority named `name`.
    pub fn new(name: &str) -> Result<Authority, String> {
        Authority::with_key(name, KeyPair::generate().map_err(err)?)
    }

    /// The authority `name` of an existing key (`key_pem`, from `key_pem()`): certificates it
    /// issues verify against the certificate made with that key and name, so a deployment
    /// can add processes later.
    pub fn from_key_pem(name: &str, key_pem: &str) -> Result<Authority, String> {
        Authority::with_key(name, KeyPair::from_pem(key_pem).map_err(err)?)
    }

    fn with_key(name: &str, key: KeyPair) -> Result<Authority, String> {
        let mut p = CertificateParams::new(Vec::<String>::new()).map_err(err)?;
        p.distinguished_name.push(DnType::CommonName, name);
        p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        dates(&mut p, Validity::default());
        let cert = p.self_signed(&key).map_err(err)?;
        Ok(Authority { cert, key })
    }

    pub fn pem(&self) -> String {
        self.cert.pem()
    }

    /// The authority's private key (keep it off the process machines).
    pub fn key_pem(&self) -> String {
        self.key.serialize_pem()
    }

    /// A certificate for process `name`, valid for the host names and addresses `hosts`
    /// (as a server) and as a client; returns (certificate PEM, key PEM).
    pub fn issue(
        &self,
        name: &str,
        hosts: &[String],
        v: Validity,
    ) -> Result<(String, String), String> {
        let mut p = CertificateParams::new(hosts.to_vec()).map_err(err)?;
        p.distinguished_name.push(DnType::CommonName, name);
        p.is_ca = IsCa::NoCa;
        p.key_usages = vec![
            KeyUsagePurpose::DigitalSignature,
            KeyUsagePurpose::KeyEncipherment,
        ];
        p.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        p.use_authority_key_identifier_extension = true;
        dates(&mut p, v);
        let key = KeyPair::generate().map_err(err)?;
        let cert = p.signed_by(&key, &self.cert, &self.key).map_err(err)?;
        Ok((cert.pem(), key.serialize_pem()))
    }
}

/// The name of the authority of run `run`.
pub fn authority_name(run: &str) -> String {
    format!("dscp run {run} authority")
}

/// The files of one process in a TLS folder.
pub struct ProcessFiles {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl ProcessFiles {
    pub fn of(dir: &Path, name: &str) -> ProcessFiles {
        ProcessFiles {
            ca: dir.join("ca.pem"),
            cert: dir.join(format!("{name}.pem")),
            key: dir.join(format!("{name}-key.pem")),
        }
    }
}

/// Adds the TLS settings to a Zenoh config: `listen` side for the router, `connect` side
/// for a client; mutual authentication either way.
pub fn configure(cfg: &mut Value, files: &ProcessFiles, router: bool) {
    let path = |p: &Path| json!(p.display().to_string());
    let mut tls = json!({
        "root_ca_certificate": path(&files.ca),
        "enable_mtls": true,
    });
    let side = if router { "listen" } else { "connect" };
    tls[format!("{side}_certificate")] = path(&files.cert);
    tls[format!("{side}_private_key")] = path(&files.key);
    if cfg.get("transport").is_none() {
        cfg["transport"] = json!({});
    }
    cfg["transport"]["link"] = json!({ "tls": tls });
}

/// The host names and addresses a certificate should name for the endpoints given
/// (`tls/HOST:PORT`), plus localhost.
pub fn hosts_of(endpoints: &[&str]) -> Vec<String> {
    let mut hosts = vec!["localhost".to_string(), "127.0.0.1".to_string()];
    for e in endpoints {
        let addr = e.split_once('/').map_or(*e, |(_, a)| a);
        let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h);
        let host = host.trim_start_matches('[').trim_end_matches(']');
        if !host.is_empty() && host != "0.0.0.0" && !hosts.iter().any(|h| h == host) {
            hosts.push(host.to_string());
        }
    }
    hosts
}
