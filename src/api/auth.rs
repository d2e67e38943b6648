//! Authentication, authorisation, rate limit and deadline: one tower layer that every
//! handmodel RPC passes through (health and reflection stay open). A request that passes
//! carries a [`RequestContext`] (its `Caller` and deadline) in its extensions; every handler
//! scopes its work by that caller's clinic.
//!
//! Keys are looked up by their public id and checked against the stored SHA-256 digest in
//! constant time. Looked-up keys are kept for `key_cache_ttl` (so a warm call reads no database);
//! a revocation therefore takes effect within that time.

use std::collections::HashMap;
use std::future::Future;
use std::num::NonZeroU32;
use std::pin::Pin;
use std::sync::{Arc, RwLock};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota, RateLimiter};
use tonic::{Request, Status};

use super::error::{ApiError, ApiResult};
use super::methods::{self, Access, Method, PACKAGE_PREFIX};
use crate::domain::{ApiKeyId, ApiKeyToken, Caller, ClinicId, Role, SecretDigest};
use crate::store::TenancyRepository;

/// What the layer found out about a request; handlers read it with [`context`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestContext {
    pub caller: Caller,
    /// When the answer is due (the client's `grpc-timeout` or the server's limit, the sooner).
    pub deadline: Option<Instant>,
    /// The client's own `grpc-timeout` alone. A session's sample stream lasts as long as the
    /// session records (the idle limit and keepalive end a vanished client's), so the server's
    /// limit, meant for one call's work, does not cut it; a deadline the client set still does.
    pub client_deadline: Option<Instant>,
}

/// The request's context (always present behind [`AuthLayer`]; its absence is refused).
pub fn context<T>(req: &Request<T>) -> ApiResult<RequestContext> {
    req.extensions()
        .get::<RequestContext>()
        .copied()
        .ok_or(ApiError::Unauthenticated("the request was not authenticated"))
}

/// Settings of the layer (configuration; defaults in `config`).
#[derive(Debug, Clone, Copy)]
pub struct AuthSettings {
    /// How long a looked-up key is trusted before it is read again (revocation delay).
    pub key_cache_ttl: Duration,
    /// Sustained requests per second per key (`None`: no limit).
    pub rate_per_key: Option<NonZeroU32>,
    /// Requests a key may make at once above the sustained rate.
    pub rate_burst: NonZeroU32,
    /// Longest time any call may take (`None`: only the client's deadline). The layer enforces it
    /// on handlers; the workers of streaming calls read it from [`RequestContext::deadline`],
    /// except a session's sample ingest (see [`RequestContext::client_deadline`]).
    pub request_timeout: Option<Duration>,
}

#[derive(Debug, Clone, Copy)]
struct CachedKey {
    /// `None`: no such key (negative entries stop a flood of unknown ids from reaching the database).
    key: Option<KnownKey>,
    fetched: Instant,
}

#[derive(Debug, Clone, Copy)]
struct KnownKey {
    clinic: ClinicId,
    digest: SecretDigest,
    role: Role,
    revoked: bool,
}

/// Most keys kept; a full cache starts over (refilled from the store on demand).
const KEY_CACHE_CAPACITY: usize = 10_000;

pub struct Authenticator {
    keys: Arc<dyn TenancyRepository>,
    cache: RwLock<HashMap<ApiKeyId, CachedKey>>,
    limiter: Option<DefaultKeyedRateLimiter<ApiKeyId>>,
    settings: AuthSettings,
}

impl Authenticator {
    pub fn new(keys: Arc<dyn TenancyRepository>, settings: AuthSettings) -> Authenticator {
        let limiter = settings
            .rate_per_key
            .map(|rate| RateLimiter::keyed(Quota::per_second(rate).allow_burst(settings.rate_burst)));
        Authenticator {
            keys,
            cache: RwLock::new(HashMap::new()),
            limiter,
            settings,
        }
    }

    async fn key(&self, id: ApiKeyId) -> ApiResult<Option<KnownKey>> {
        self.key_fetched_within(id, self.settings.key_cache_ttl).await
    }

    /// The key as the store had it no longer than `max_age` ago (the cache, or a fresh read).
    async fn key_fetched_within(&self, id: ApiKeyId, max_age: Duration) -> ApiResult<Option<KnownKey>> {
        let now = Instant::now();
        if let Ok(cache) = self.cache.read()
            && let Some(entry) = cache.get(&id)
            && now.duration_since(entry.fetched) < max_age
        {
            return Ok(entry.key);
        }
        let key = self.keys.find_api_key(id).await?.map(|r| KnownKey {
            clinic: r.clinic,
            digest: r.digest,
            role: r.role,
            revoked: r.revoked_at.is_some(),
        });
        if let Ok(mut cache) = self.cache.write() {
            if cache.len() >= KEY_CACHE_CAPACITY {
                cache.clear();
            }
            cache.insert(id, CachedKey { key, fetched: now });
        }
        Ok(key)
    }

    /// The caller of a request to `method` with these headers, or why there is none.
    pub async fn authenticate(&self, method: &'static Method, headers: &http::HeaderMap) -> ApiResult<Caller> {
        let value = headers
            .get(http::header::AUTHORIZATION)
            .ok_or(ApiError::Unauthenticated(
                "missing authorization metadata (Bearer API key)",
            ))?;
        let text = value
            .to_str()
            .map_err(|_| ApiError::Unauthenticated("authorization metadata is not text"))?;
        let token = text
            .strip_prefix("Bearer ")
            .or_else(|| text.strip_prefix("bearer "))
            .ok_or(ApiError::Unauthenticated(
                "authorization metadata is not \"Bearer <API key>\"",
            ))?;
        let token =
            ApiKeyToken::parse(token.trim()).ok_or(ApiError::Unauthenticated("not an API key of this service"))?;
        let key = self
            .key(token.id)
            .await?
            .filter(|k| token.matches(&k.digest))
            .ok_or(ApiError::Unauthenticated("unknown API key"))?;
        if key.revoked {
            return Err(ApiError::Unauthenticated("the API key was revoked"));
        }
        if method.access == Access::Write && key.role == Role::ReadOnly {
            return Err(ApiError::PermissionDenied { method: method.name });
        }
        if let Some(limiter) = &self.limiter
            && let Err(not_until) = limiter.check_key(&token.id)
        {
            return Err(ApiError::RateLimited {
                retry_after: not_until.wait_time_from(DefaultClock::default().now()),
            });
        }
        Ok(Caller {
            clinic: key.clinic,
            key: token.id,
            role: key.role,
            method: method.name,
        })
    }
}

/// Shortest interval between the key checks of an open stream (with a key cache TTL of 0, the
/// streams of a key would otherwise read the store on every message).
const MIN_STREAM_KEY_RECHECK: Duration = Duration::from_millis(20);

/// The key of a streaming call, checked again while the stream runs: a stream outlives the
/// auth layer's check at its start, and a revoked key must end it, not only refuse new calls.
#[derive(Clone)]
pub struct KeyWatch {
    auth: Arc<Authenticator>,
    key: ApiKeyId,
}

impl std::fmt::Debug for KeyWatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KeyWatch")
            .field("key", &self.key)
            .finish_non_exhaustive()
    }
}

impl KeyWatch {
    /// How often a stream that waits re-checks its key: half the key cache TTL, so that a
    /// revocation ends the stream within the TTL (a check reads the store once the cached entry
    /// is older than this).
    pub fn period(&self) -> Duration {
        (self.auth.settings.key_cache_ttl / 2).max(MIN_STREAM_KEY_RECHECK)
    }

    /// UNAUTHENTICATED once the key has been revoked or deleted.
    pub async fn check(&self) -> ApiResult<()> {
        match self.auth.key_fetched_within(self.key, self.period()).await? {
            Some(key) if !key.revoked => Ok(()),
            Some(_) => Err(ApiError::Unauthenticated(
                "the API key was revoked while the stream was open",
            )),
            None => Err(ApiError::Unauthenticated("the API key no longer exists")),
        }
    }
}

/// The key watch of a request (present behind [`AuthLayer`]; its absence is refused).
pub fn key_watch<T>(req: &Request<T>) -> ApiResult<KeyWatch> {
    req.extensions()
        .get::<KeyWatch>()
        .cloned()
        .ok_or(ApiError::Unauthenticated("the request was not authenticated"))
}

/// Answers are cut this much before the deadline so that the caller gets this service's
/// DEADLINE_EXCEEDED and not the transport's own (it answers CANCELLED at the deadline itself;
/// tokio timers tick in milliseconds).
const DEADLINE_MARGIN: Duration = Duration::from_millis(2);

/// The `grpc-timeout` header: 1-8 digits and a unit (H, M, S, m, u, n), per the gRPC spec.
pub fn parse_grpc_timeout(value: &str) -> Option<Duration> {
    let (digits, unit) = value.split_at_checked(value.len().checked_sub(1)?)?;
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// The request's deadline (the sooner of the client's `grpc-timeout` and the server's limit)
/// and the client's own, from one parse of the header (this runs for every call).
fn deadlines(headers: &http::HeaderMap, server: Option<Duration>, now: Instant) -> (Option<Instant>, Option<Instant>) {
    let client = headers
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout);
    let timeout = match (client, server) {
        (Some(c), Some(s)) => Some(c.min(s)),
        (c, s) => c.or(s),
    };
    let at = |t: Duration| now + t.saturating_sub(DEADLINE_MARGIN);
    (timeout.map(at), client.map(at))
}

#[cfg(test)]
fn deadline(headers: &http::HeaderMap, server: Option<Duration>, now: Instant) -> Option<Instant> {
    deadlines(headers, server, now).0
}

/// An unknown method of our package still needs a valid read-write key (the router then answers
/// UNIMPLEMENTED): nobody learns anything without credentials.
static UNKNOWN_METHOD: Method = Method {
    path: "",
    name: "unknown",
    access: Access::Write,
};

#[derive(Clone)]
pub struct AuthLayer {
    auth: Arc<Authenticator>,
}

impl AuthLayer {
    pub fn new(auth: Arc<Authenticator>) -> AuthLayer {
        AuthLayer { auth }
    }
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = Auth<S>;
    fn layer(&self, inner: S) -> Auth<S> {
        Auth {
            inner,
            auth: self.auth.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Auth<S> {
    inner: S,
    auth: Arc<Authenticator>,
}

impl<S, B, RB> tower::Service<http::Request<B>> for Auth<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<RB>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
    RB: Default + Send + 'static,
{
    type Response = http::Response<RB>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        // The service that was polled ready serves this request; a clone takes its place.
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let path = req.uri().path();
        if !path.starts_with(PACKAGE_PREFIX) {
            return Box::pin(inner.call(req));
        }
        let method = methods::lookup(path).unwrap_or(&UNKNOWN_METHOD);
        let auth = self.auth.clone();
        // The clock starts on arrival: the key lookup (a database read on a cache miss) counts
        // against the deadline like the rest of the call.
        let (deadline, client_deadline) = deadlines(req.headers(), auth.settings.request_timeout, Instant::now());
        Box::pin(async move {
            let call = async {
                let caller = match auth.authenticate(method, req.headers()).await {
                    Ok(caller) => caller,
                    Err(e) => {
                        tracing::info!(method = method.name, error = %e, "rpc refused");
                        return Ok(Status::from(e).into_http());
                    }
                };
                req.extensions_mut().insert(KeyWatch {
                    auth: auth.clone(),
                    key: caller.key,
                });
                req.extensions_mut().insert(RequestContext {
                    caller,
                    deadline,
                    client_deadline,
                });
                inner.call(req).await
            };
            match deadline {
                None => call.await,
                Some(at) => match tokio::time::timeout_at(at.into(), call).await {
                    Ok(answer) => answer,
                    Err(_) => Ok(Status::from(ApiError::DeadlineExceeded).into_http()),
                },
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::StoreError;

    #[test]
    fn grpc_timeouts_parse_per_spec() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("99999999n"), Some(Duration::from_nanos(99_999_999)));
        for bad in ["", "m", "100", "123456789m", "1x", "-1S", "1.5S", "１S"] {
            assert_eq!(parse_grpc_timeout(bad), None, "{bad:?}");
        }
    }

    /// A key store that answers after `delay` (a lookup stuck behind a lock).
    struct SlowKeys {
        delay: Duration,
        key: crate::store::ApiKeyRecord,
    }

    #[async_trait::async_trait]
    impl TenancyRepository for SlowKeys {
        async fn create_clinic(&self, _: &str) -> Result<crate::store::ClinicRecord, StoreError> {
            unreachable!("not used by the layer")
        }
        async fn list_clinics(&self) -> Result<Vec<crate::store::ClinicRecord>, StoreError> {
            unreachable!("not used by the layer")
        }
        async fn create_api_key(
            &self,
            _: ClinicId,
            _: crate::store::NewApiKey,
        ) -> Result<crate::store::ApiKeyRecord, StoreError> {
            unreachable!("not used by the layer")
        }
        async fn find_api_key(&self, id: ApiKeyId) -> Result<Option<crate::store::ApiKeyRecord>, StoreError> {
            tokio::time::sleep(self.delay).await;
            Ok((id == self.key.id).then(|| self.key.clone()))
        }
        async fn list_api_keys(&self, _: Option<ClinicId>) -> Result<Vec<crate::store::ApiKeyRecord>, StoreError> {
            unreachable!("not used by the layer")
        }
        async fn revoke_api_key(&self, _: ApiKeyId) -> Result<crate::store::ApiKeyRecord, StoreError> {
            unreachable!("not used by the layer")
        }
        async fn bootstrap(
            &self,
            _: &str,
            _: crate::store::NewApiKey,
        ) -> Result<Option<crate::store::ClinicRecord>, StoreError> {
            unreachable!("not used by the layer")
        }
        async fn list_audit(
            &self,
            _: Option<ClinicId>,
            _: i64,
            _: u32,
        ) -> Result<Vec<crate::store::AuditRecord>, StoreError> {
            unreachable!("not used by the layer")
        }
    }

    /// The deadline runs from the request's arrival, so a slow key lookup counts against it.
    #[tokio::test]
    async fn a_slow_key_lookup_still_ends_at_the_deadline() {
        use tower::{Layer, Service, ServiceExt};
        let token = ApiKeyToken::generate();
        let key = crate::store::ApiKeyRecord {
            id: token.id,
            clinic: ClinicId::new_random(),
            digest: token.digest(),
            role: Role::ReadWrite,
            label: String::new(),
            created_at: 0,
            revoked_at: None,
        };
        let settings = AuthSettings {
            key_cache_ttl: Duration::ZERO,
            rate_per_key: None,
            rate_burst: NonZeroU32::MIN,
            request_timeout: Some(Duration::from_secs(1)),
        };
        let keys = Arc::new(SlowKeys {
            delay: Duration::from_secs(3),
            key,
        });
        let inner = tower::service_fn(|_: http::Request<()>| async {
            Ok::<_, std::convert::Infallible>(http::Response::new(String::from("answered")))
        });
        let mut service = AuthLayer::new(Arc::new(Authenticator::new(keys, settings))).layer(inner);
        let request = http::Request::builder()
            .uri("/handmodel.v1.PatientService/GetPatient")
            .header("authorization", format!("Bearer {}", token.reveal()))
            .body(())
            .expect("request");
        let start = Instant::now();
        let response = service
            .ready()
            .await
            .expect("ready")
            .call(request)
            .await
            .expect("answers");
        let took = start.elapsed();
        let status = Status::from_header_map(response.headers()).expect("a gRPC status");
        assert_eq!(status.code(), tonic::Code::DeadlineExceeded, "{status:?}");
        assert!(response.body().is_empty(), "the handler must not have run");
        // The lookup takes 3 s; the answer comes at the 1 s deadline (less the margin).
        assert!(took < Duration::from_millis(2500), "answered after {took:?}");
        assert!(took >= Duration::from_millis(990), "answered early, after {took:?}");
    }

    #[test]
    fn the_sooner_deadline_wins() {
        let now = Instant::now();
        let mut headers = http::HeaderMap::new();
        assert_eq!(deadline(&headers, None, now), None);
        let server = Some(Duration::from_secs(10));
        assert_eq!(
            deadline(&headers, server, now),
            Some(now + Duration::from_secs(10) - DEADLINE_MARGIN)
        );
        assert_eq!(deadlines(&headers, server, now).1, None, "no client deadline");
        headers.insert("grpc-timeout", http::HeaderValue::from_static("50m"));
        assert_eq!(deadline(&headers, server, now), Some(now + Duration::from_millis(48)));
        assert_eq!(
            deadlines(&headers, server, now).1,
            Some(now + Duration::from_millis(48))
        );
        headers.insert("grpc-timeout", http::HeaderValue::from_static("1H"));
        assert_eq!(
            deadline(&headers, server, now),
            Some(now + Duration::from_secs(10) - DEADLINE_MARGIN)
        );
        // The client's own deadline stays the client's, however far off.
        assert_eq!(
            deadlines(&headers, server, now).1,
            Some(now + Duration::from_secs(3600) - DEADLINE_MARGIN)
        );
    }
}
