//! Who may do what: bearer tokens read from a credentials file, each naming an identity and its
//! scopes, checked in every handler (tonic's interceptors do not see the method).
//!
//! Scopes: [`Scope::Plan`] for Plan, PlanStream and ListRobots; [`Scope::Admin`] for Reload.
//! A missing or unknown token is UNAUTHENTICATED, a known one without the scope
//! PERMISSION_DENIED. Without a credentials file the server is open for planning (every caller
//! is `anonymous`) and closed for administration: Reload over gRPC is refused and SIGHUP is
//! the way to reload.
//!
//! The file is TOML, one `[[identity]]` per robot or operator; tokens are stored as their
//! SHA-256 (`hint-server token` makes one and prints the entry):
//!
//! ```toml
//! [[identity]]
//! name = "robot-7"
//! scopes = ["plan"]
//! token_sha256 = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"
//! ```
//!
//! Tokens are compared as hashes in constant time against every entry (no early exit), so the
//! time a check takes does not say how much of a token matched.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use serde::Deserialize;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tonic::Status;
use tonic::metadata::MetadataMap;

/// What a credential allows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scope {
    /// Plan, PlanStream, ListRobots.
    Plan,
    /// Reload.
    Admin,
}

impl Scope {
    fn name(self) -> &'static str {
        match self {
            Scope::Plan => "plan",
            Scope::Admin => "admin",
        }
    }
}

/// Who a request comes from.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Identity {
    /// The credential's name, or `anonymous` without a credentials file.
    pub name: String,
    /// The key fairness counts by: the name, or the peer address for anonymous callers (each
    /// robot has its own connection).
    pub key: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    #[serde(default)]
    identity: Vec<Entry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Entry {
    name: String,
    scopes: Vec<Scope>,
    token_sha256: String,
}

struct Known {
    name: String,
    scopes: Vec<Scope>,
    hash: [u8; 32],
}

/// The credentials a server checks requests against.
pub struct Credentials {
    path: Option<PathBuf>,
    known: Vec<Known>,
}

/// SHA-256 of a token, as stored in the credentials file (lower-case hex).
pub fn token_hash(token: &str) -> String {
    Sha256::digest(token.as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
}

/// One `[[identity]]` entry of a credentials file for `token` (stored hashed).
pub fn credentials_entry(name: &str, scopes: &[&str], token: &str) -> String {
    let scopes: Vec<String> = scopes.iter().map(|s| format!("\"{s}\"")).collect();
    format!(
        "[[identity]]\nname = \"{name}\"\nscopes = [{}]\ntoken_sha256 = \"{}\"\n",
        scopes.join(", "),
        token_hash(token)
    )
}

fn parse_hex32(s: &str) -> Option<[u8; 32]> {
    if s.len() != 64 || !s.is_ascii() {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, byte) in out.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

impl Credentials {
    /// No credentials file: planning is open to anyone, administration to no one.
    pub fn open() -> Self {
        Self { path: None, known: Vec::new() }
    }

    /// Reads a credentials file.
    ///
    /// # Errors
    /// A message naming the file and, for a bad entry, its index and field.
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("credentials file {}: {e}", path.display()))?;
        let file: File = toml::from_str(&text)
            .map_err(|e| format!("credentials file {}: {e}", path.display()))?;
        let mut known = Vec::new();
        for (i, e) in file.identity.into_iter().enumerate() {
            let at = format!("credentials file {}: identity {} ('{}')", path.display(), i, e.name);
            if e.name.trim().is_empty() {
                return Err(format!("{at}: name is empty"));
            }
            if e.scopes.is_empty() {
                return Err(format!("{at}: scopes is empty (valid: plan, admin)"));
            }
            let hash = parse_hex32(&e.token_sha256.to_ascii_lowercase()).ok_or_else(|| {
                format!("{at}: token_sha256 must be 64 hex digits (`hint-server token` makes one)")
            })?;
            if known.iter().any(|k: &Known| k.hash == hash) {
                return Err(format!("{at}: the same token as an earlier identity"));
            }
            known.push(Known { name: e.name, scopes: e.scopes, hash });
        }
        if known.is_empty() {
            return Err(format!(
                "credentials file {}: no [[identity]] entries (nobody could connect)",
                path.display()
            ));
        }
        Ok(Self { path: Some(path.to_path_buf()), known })
    }

    /// The file these came from (reloaded with the models).
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    /// Identities known (0 when open).
    pub fn len(&self) -> usize {
        self.known.len()
    }

    /// Whether no identity is known (the open mode).
    pub fn is_empty(&self) -> bool {
        self.known.is_empty()
    }

    /// Checks a request's `authorization: Bearer TOKEN` against `scope`; `peer` names an
    /// anonymous caller for fairness.
    ///
    /// # Errors
    /// UNAUTHENTICATED without a known token, PERMISSION_DENIED without the scope.
    pub fn authorize(
        &self,
        metadata: &MetadataMap,
        scope: Scope,
        peer: Option<std::net::SocketAddr>,
    ) -> Result<Identity, Status> {
        if self.path.is_none() {
            return match scope {
                Scope::Plan => Ok(Identity {
                    name: "anonymous".into(),
                    key: peer.map_or_else(|| "anonymous".into(), |p| format!("anonymous@{p}")),
                }),
                Scope::Admin => Err(Status::permission_denied(
                    "this server has no credentials file (--tokens), so nobody holds the admin \
                     scope; reload with SIGHUP",
                )),
            };
        }
        let token = metadata
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer ").or_else(|| v.strip_prefix("bearer ")))
            .map(str::trim)
            .ok_or_else(|| {
                Status::unauthenticated("missing credentials: send `authorization: Bearer TOKEN`")
            })?;
        let presented: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        let mut found: Option<&Known> = None;
        for k in &self.known {
            if bool::from(k.hash.ct_eq(&presented)) {
                found = Some(k);
            }
        }
        let k = found.ok_or_else(|| Status::unauthenticated("unknown token"))?;
        if !k.scopes.contains(&scope) {
            return Err(Status::permission_denied(format!(
                "identity '{}' lacks the '{}' scope",
                k.name,
                scope.name()
            )));
        }
        Ok(Identity { name: k.name.clone(), key: k.name.clone() })
    }
}

/// Requests each identity holds in the planning queue (admitted, not yet answered or dropped),
/// and their cost ([`super::admission`]).
#[derive(Default)]
pub struct QueueShares {
    held: Mutex<HashMap<String, (usize, f64)>>,
}

/// One admitted request's share; given back when dropped (its job answered or thrown away).
pub struct Share {
    owner: Arc<QueueShares>,
    key: String,
    cost: f64,
}

impl QueueShares {
    /// Takes a share of `cost` for `key` unless it already holds `max` requests or the cost
    /// would pass `max_cost` (a request alone may pass it: the per-request cap bounds that).
    pub fn try_take(
        self: &Arc<Self>,
        key: &str,
        max: usize,
        cost: f64,
        max_cost: f64,
    ) -> Option<Share> {
        let mut held = self.held.lock().ok()?;
        let (n, c) = held.entry(key.to_string()).or_insert((0, 0.0));
        if *n >= max || (*n > 0 && *c + cost > max_cost) {
            return None;
        }
        *n += 1;
        *c += cost;
        Some(Share { owner: self.clone(), key: key.to_string(), cost })
    }

    /// Requests held by `key` now.
    pub fn held(&self, key: &str) -> usize {
        self.held.lock().map(|h| h.get(key).map_or(0, |v| v.0)).unwrap_or(0)
    }

    /// Cost held by `key` now, reference plans.
    pub fn held_cost(&self, key: &str) -> f64 {
        self.held.lock().map(|h| h.get(key).map_or(0.0, |v| v.1)).unwrap_or(0.0)
    }
}

impl Drop for Share {
    fn drop(&mut self) {
        if let Ok(mut held) = self.owner.held.lock()
            && let Some((n, c)) = held.get_mut(&self.key)
        {
            *n -= 1;
            *c -= self.cost;
            if *n == 0 {
                held.remove(&self.key);
            }
        }
    }
}

/// Per-identity token buckets: at most `rate` plans per second on average, bursts of up to one
/// second's worth. A robot that floods gets RESOURCE_EXHAUSTED for the excess before any of it
/// costs compute (a queue share alone bounds what waits, not what runs).
#[derive(Default)]
pub struct RateLimits {
    buckets: Mutex<HashMap<String, (f64, std::time::Instant)>>,
}

impl RateLimits {
    /// Takes one token of `key`'s bucket (refilled at `rate` per second, holding at most
    /// `max(rate, 1)`); false when it is empty.
    pub fn try_take(&self, key: &str, rate: f64) -> bool {
        let now = std::time::Instant::now();
        let cap = rate.max(1.0);
        let Ok(mut b) = self.buckets.lock() else { return true };
        if b.len() > 4096 {
            // Forget identities idle for a minute (anonymous callers come and go by address).
            b.retain(|_, (_, t)| now.duration_since(*t).as_secs() < 60);
        }
        let (tokens, last) = b.entry(key.to_string()).or_insert((cap, now));
        *tokens = (*tokens + now.duration_since(*last).as_secs_f64() * rate).min(cap);
        *last = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_token(t: &str) -> MetadataMap {
        let mut m = MetadataMap::new();
        m.insert("authorization", format!("Bearer {t}").parse().unwrap());
        m
    }

    fn file(text: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("tokens.toml");
        std::fs::write(&p, text).unwrap();
        (dir, p)
    }

    #[test]
    fn tokens_grant_their_scopes_only() {
        let text = format!(
            "[[identity]]\nname = \"robot-1\"\nscopes = [\"plan\"]\ntoken_sha256 = \"{}\"\n\
             [[identity]]\nname = \"ops\"\nscopes = [\"plan\", \"admin\"]\ntoken_sha256 = \"{}\"\n",
            token_hash("robot-secret"),
            token_hash("ops-secret").to_uppercase()
        );
        let (_d, p) = file(&text);
        let c = Credentials::load(&p).unwrap();
        assert_eq!(c.len(), 2);
        let id = c.authorize(&with_token("robot-secret"), Scope::Plan, None).unwrap();
        assert_eq!(id.name, "robot-1");
        let e = c.authorize(&with_token("robot-secret"), Scope::Admin, None).unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
        assert!(e.message().contains("robot-1") && e.message().contains("admin"));
        assert_eq!(c.authorize(&with_token("ops-secret"), Scope::Admin, None).unwrap().name, "ops");
        for bad in [with_token("robot-secre"), with_token(""), MetadataMap::new()] {
            let e = c.authorize(&bad, Scope::Plan, None).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e:?}");
        }
    }

    #[test]
    fn open_mode_plans_for_anyone_and_administers_for_no_one() {
        let c = Credentials::open();
        let peer = "10.0.0.7:4000".parse().ok();
        let id = c.authorize(&MetadataMap::new(), Scope::Plan, peer).unwrap();
        assert_eq!((id.name.as_str(), id.key.as_str()), ("anonymous", "anonymous@10.0.0.7:4000"));
        let e = c.authorize(&with_token("x"), Scope::Admin, peer).unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied);
    }

    #[test]
    fn bad_files_name_the_entry_and_field() {
        let h = token_hash("a");
        for (text, want) in [
            (
                "[[identity]]\nname = \"r\"\nscopes = [\"plan\"]\ntoken_sha256 = \"abc\"\n",
                "token_sha256",
            ),
            (
                &*format!("[[identity]]\nname = \"r\"\nscopes = []\ntoken_sha256 = \"{h}\"\n"),
                "scopes",
            ),
            (
                &*format!(
                    "[[identity]]\nname = \"r\"\nscopes = [\"root\"]\ntoken_sha256 = \"{h}\"\n"
                ),
                "root",
            ),
            (
                &*format!("[[identity]]\nname = \"r\"\nscopes = [\"plan\"]\ntoken = \"{h}\"\n"),
                "token",
            ),
            (
                &*format!(
                    "[[identity]]\nname = \"a\"\nscopes = [\"plan\"]\ntoken_sha256 = \"{h}\"\n\
                     [[identity]]\nname = \"b\"\nscopes = [\"plan\"]\ntoken_sha256 = \"{h}\"\n"
                ),
                "identity 1 ('b'): the same token",
            ),
            ("", "no [[identity]]"),
        ] {
            let (_d, p) = file(text);
            let e = Credentials::load(&p).err().unwrap();
            assert!(e.contains("tokens.toml") && e.contains(want), "{want}: {e}");
        }
        let e = Credentials::load(Path::new("/nonexistent/tokens.toml")).err().unwrap();
        assert!(e.contains("/nonexistent/tokens.toml"), "{e}");
    }

    #[test]
    fn rates_are_limited_per_key() {
        let r = RateLimits::default();
        let taken = (0..20).filter(|_| r.try_take("flooder", 5.0)).count();
        assert_eq!(taken, 5, "a burst of one second's worth");
        assert!(r.try_take("robot-2", 5.0), "another identity is unaffected");
        std::thread::sleep(std::time::Duration::from_millis(450));
        let again = (0..20).filter(|_| r.try_take("flooder", 5.0)).count();
        assert!((2..=3).contains(&again), "refilled at 5 per second: {again}");
    }

    #[test]
    fn shares_are_capped_per_key_and_given_back() {
        let q = Arc::new(QueueShares::default());
        let a: Vec<Share> = (0..3).filter_map(|_| q.try_take("flooder", 3, 1.0, 100.0)).collect();
        assert_eq!(a.len(), 3);
        assert!(q.try_take("flooder", 3, 1.0, 100.0).is_none());
        assert!(q.try_take("robot-2", 3, 1.0, 100.0).is_some(), "another identity is unaffected");
        drop(a);
        assert_eq!(q.held("flooder"), 0);
        assert!(q.try_take("flooder", 3, 1.0, 100.0).is_some());
    }

    #[test]
    fn shares_are_capped_by_cost_too() {
        let q = Arc::new(QueueShares::default());
        let heavy = q.try_take("heavy", 8, 12.0, 16.0).expect("a request alone may be heavy");
        assert!(q.try_take("heavy", 8, 12.0, 16.0).is_none(), "24 would pass the cost share 16");
        let light = q.try_take("heavy", 8, 4.0, 16.0).expect("16 fits");
        assert!((q.held_cost("heavy") - 16.0).abs() < 1e-9);
        drop((heavy, light));
        assert_eq!(q.held_cost("heavy"), 0.0);
    }
}
