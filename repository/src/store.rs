//! Opening the store behind a repository location, and the counted requests the repository
//! makes to it.
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use bytes::Bytes;
use futures_util::TryStreamExt as _;
use object_store::client::{HttpClient, HttpConnector, HttpError, HttpRequest, HttpResponse, HttpService};
use object_store::path::Path;
use object_store::{
    ClientOptions, ObjectMeta, ObjectStore, ObjectStoreExt as _, PutMode, PutOptions, PutPayload, RetryConfig,
};

use crate::error::{Error, Result};

/// How the repository talks to its store.
#[derive(Clone, Debug)]
pub struct Options {
    /// Store options as `(key, value)`, applied over the environment: object_store's
    /// configuration keys, e.g. `aws_endpoint`, `aws_allow_http`, `aws_region`. Must be empty
    /// for a local folder.
    pub store: Vec<(String, String)>,
    /// Retries of a failed request (connection refused, 5xx, timeout) before it is an error.
    pub max_retries: usize,
    /// Longest time spent retrying one request.
    pub retry_timeout: Duration,
    /// Connect timeout, unless the environment sets one (`AWS_CONNECT_TIMEOUT`, ...).
    pub connect_timeout: Duration,
    /// Request timeout, unless the environment sets one (`AWS_TIMEOUT`, ...).
    pub request_timeout: Duration,
    /// Largest manifest or module file read, in bytes (prr-engine's default limit).
    pub max_file_bytes: u64,
}

impl Default for Options {
    fn default() -> Self {
        // A poll that cannot reach the store should say so within seconds, not object_store's
        // default of 10 retries within 3 minutes: the caller keeps what it has and polls again.
        Options {
            store: Vec::new(),
            max_retries: 3,
            retry_timeout: Duration::from_secs(10),
            connect_timeout: Duration::from_secs(5),
            request_timeout: Duration::from_secs(60),
            max_file_bytes: 256 << 20,
        }
    }
}

/// What the repository has asked of its store so far (see [`crate::Repository::counters`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// LIST calls (one walk of a prefix; a store may answer it in several pages).
    pub lists: u64,
    /// GET calls (manifests, module files, claims).
    pub gets: u64,
    /// PUT calls.
    pub puts: u64,
    /// DELETE calls.
    pub deletes: u64,
    /// Calls that failed for another reason than "not found" or "already exists".
    pub errors: u64,
    /// HTTP requests sent, pages and retries included (0 for a local folder).
    pub http_requests: u64,
    /// Conditional creates that found the object taken (a publish that lost a version number).
    pub lost_creates: u64,
}

impl Counters {
    /// What was counted between `earlier` and `self`.
    pub fn since(&self, earlier: &Counters) -> Counters {
        Counters {
            lists: self.lists - earlier.lists,
            gets: self.gets - earlier.gets,
            puts: self.puts - earlier.puts,
            deletes: self.deletes - earlier.deletes,
            errors: self.errors - earlier.errors,
            http_requests: self.http_requests - earlier.http_requests,
            lost_creates: self.lost_creates - earlier.lost_creates,
        }
    }
}

#[derive(Debug, Default)]
struct AtomicCounters {
    lists: AtomicU64,
    gets: AtomicU64,
    puts: AtomicU64,
    deletes: AtomicU64,
    errors: AtomicU64,
    http_requests: AtomicU64,
    lost_creates: AtomicU64,
}

/// Counts every HTTP request of the store's client.
#[derive(Debug)]
struct CountingConnector(Arc<AtomicCounters>);

impl HttpConnector for CountingConnector {
    fn connect(&self, options: &ClientOptions) -> object_store::Result<HttpClient> {
        let inner = object_store::client::ReqwestConnector::default().connect(options)?;
        Ok(HttpClient::new(CountingService { inner, counters: self.0.clone() }))
    }
}

#[derive(Debug)]
struct CountingService {
    inner: HttpClient,
    counters: Arc<AtomicCounters>,
}

#[async_trait::async_trait]
impl HttpService for CountingService {
    async fn call(&self, req: HttpRequest) -> Result<HttpResponse, HttpError> {
        self.counters.http_requests.fetch_add(1, Ordering::Relaxed);
        self.inner.execute(req).await
    }
}

/// What a GET found.
#[derive(Clone, Debug)]
pub(crate) enum Got {
    /// No such object.
    Missing,
    /// An object of this many bytes, over the limit: not read.
    TooLarge(u64),
    /// The object's bytes.
    Found(Bytes),
}

impl Got {
    /// The bytes, or the reason there are none, for a refusal.
    pub fn bytes(self, what: &str, max_bytes: u64) -> Result<Bytes, String> {
        match self {
            Got::Found(b) => Ok(b),
            Got::Missing => Err(format!("{what} is missing")),
            Got::TooLarge(n) => Err(format!("{what} is {n} bytes, over the limit of {max_bytes} bytes")),
        }
    }
}

/// Whether a conditional create made the object.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Created {
    /// It is ours.
    Created,
    /// Another one was there first.
    Exists,
}

/// The store and its accounting.
#[derive(Clone, Debug)]
pub(crate) struct Store {
    inner: Arc<dyn ObjectStore>,
    /// The location as given, for messages (`s3://bucket/prefix`, `./models`).
    pub location: String,
    counters: Arc<AtomicCounters>,
}

/// `s3://bucket/prefix` as `("bucket", "prefix")`.
fn bucket_and_prefix<'a>(location: &'a str, rest: &'a str) -> Result<(&'a str, &'a str)> {
    let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
    if bucket.is_empty() {
        return Err(Error::Location { location: location.into(), reason: "no bucket or container name".into() });
    }
    Ok((bucket, prefix.trim_matches('/')))
}

impl Store {
    /// Opens `location`: a local folder (created if missing), `s3://bucket/prefix`, or with the
    /// `gcp`/`azure` features `gs://bucket/prefix` and `az://container/prefix`.
    pub fn open(location: &str, options: &Options) -> Result<Store> {
        let counters = Arc::new(AtomicCounters::default());
        let bad = |reason: String| Error::Location { location: location.into(), reason };
        let (inner, prefix): (Arc<dyn ObjectStore>, &str) = match location.split_once("://") {
            None => {
                if !options.store.is_empty() {
                    return Err(bad("store options apply to object-store URLs, not to a local folder".into()));
                }
                std::fs::create_dir_all(location).map_err(|e| Error::io(location, e))?;
                let fs = object_store::local::LocalFileSystem::new_with_prefix(location)
                    .map_err(|e| bad(format!("cannot open the folder: {e}")))?;
                (Arc::new(fs), "")
            }
            Some(("s3", rest)) => {
                let (bucket, prefix) = bucket_and_prefix(location, rest)?;
                use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey};
                let mut b = AmazonS3Builder::from_env().with_bucket_name(bucket);
                for (k, v) in &options.store {
                    let key: AmazonS3ConfigKey = k.parse().map_err(|e| bad(format!("store option `{k}`: {e}")))?;
                    b = b.with_config(key, v);
                }
                for (key, value) in Self::client_defaults(options) {
                    let key = AmazonS3ConfigKey::Client(key);
                    if b.get_config_value(&key).is_none() {
                        b = b.with_config(key, value);
                    }
                }
                let s3 = b
                    .with_retry(Self::retry(options))
                    .with_http_connector(CountingConnector(counters.clone()))
                    .build()
                    .map_err(|e| bad(e.to_string()))?;
                (Arc::new(s3), prefix)
            }
            #[cfg(feature = "gcp")]
            Some(("gs", rest)) => {
                let (bucket, prefix) = bucket_and_prefix(location, rest)?;
                use object_store::gcp::{GoogleCloudStorageBuilder, GoogleConfigKey};
                let mut b = GoogleCloudStorageBuilder::from_env().with_bucket_name(bucket);
                for (k, v) in &options.store {
                    let key: GoogleConfigKey = k.parse().map_err(|e| bad(format!("store option `{k}`: {e}")))?;
                    b = b.with_config(key, v);
                }
                let gcs = b
                    .with_retry(Self::retry(options))
                    .with_http_connector(CountingConnector(counters.clone()))
                    .build()
                    .map_err(|e| bad(e.to_string()))?;
                (Arc::new(gcs), prefix)
            }
            #[cfg(feature = "azure")]
            Some(("az", rest)) => {
                let (container, prefix) = bucket_and_prefix(location, rest)?;
                use object_store::azure::{AzureConfigKey, MicrosoftAzureBuilder};
                let mut b = MicrosoftAzureBuilder::from_env().with_container_name(container);
                for (k, v) in &options.store {
                    let key: AzureConfigKey = k.parse().map_err(|e| bad(format!("store option `{k}`: {e}")))?;
                    b = b.with_config(key, v);
                }
                let az = b
                    .with_retry(Self::retry(options))
                    .with_http_connector(CountingConnector(counters.clone()))
                    .build()
                    .map_err(|e| bad(e.to_string()))?;
                (Arc::new(az), prefix)
            }
            #[cfg(not(feature = "gcp"))]
            Some(("gs", _)) => return Err(bad("gs:// needs prr-repository built with the `gcp` feature".into())),
            #[cfg(not(feature = "azure"))]
            Some(("az", _)) => return Err(bad("az:// needs prr-repository built with the `azure` feature".into())),
            Some((scheme, _)) => {
                return Err(bad(format!("unknown scheme `{scheme}://` (a local folder, s3://, gs:// or az://)")));
            }
        };
        let inner: Arc<dyn ObjectStore> = if prefix.is_empty() {
            inner
        } else {
            Arc::new(object_store::prefix::PrefixStore::new(inner, Path::from(prefix)))
        };
        Ok(Store { inner, location: location.trim_end_matches('/').to_string(), counters })
    }

    fn retry(options: &Options) -> RetryConfig {
        RetryConfig { max_retries: options.max_retries, retry_timeout: options.retry_timeout, ..Default::default() }
    }

    fn client_defaults(options: &Options) -> [(object_store::ClientConfigKey, String); 2] {
        use object_store::ClientConfigKey::{ConnectTimeout, Timeout};
        // Durations in milliseconds, as humantime reads them.
        [
            (ConnectTimeout, format!("{}ms", options.connect_timeout.as_millis())),
            (Timeout, format!("{}ms", options.request_timeout.as_millis())),
        ]
    }

    /// The underlying store.
    pub fn inner(&self) -> &Arc<dyn ObjectStore> {
        &self.inner
    }

    /// The URL (or local path) of `path`, for messages.
    pub fn url(&self, path: &Path) -> String {
        format!("{}/{path}", self.location)
    }

    /// The counters so far.
    pub fn counters(&self) -> Counters {
        let c = &self.counters;
        Counters {
            lists: c.lists.load(Ordering::Relaxed),
            gets: c.gets.load(Ordering::Relaxed),
            puts: c.puts.load(Ordering::Relaxed),
            deletes: c.deletes.load(Ordering::Relaxed),
            errors: c.errors.load(Ordering::Relaxed),
            http_requests: c.http_requests.load(Ordering::Relaxed),
            lost_creates: c.lost_creates.load(Ordering::Relaxed),
        }
    }

    fn failed(&self, path: &Path, operation: &'static str, source: object_store::Error) -> Error {
        self.counters.errors.fetch_add(1, Ordering::Relaxed);
        Error::Store { object: self.url(path), operation, source }
    }

    /// Every object under `prefix` (all pages).
    pub async fn list(&self, prefix: Option<&Path>) -> Result<Vec<ObjectMeta>> {
        self.counters.lists.fetch_add(1, Ordering::Relaxed);
        self.inner
            .list(prefix)
            .try_collect()
            .await
            .map_err(|e| self.failed(prefix.unwrap_or(&Path::default()), "LIST", e))
    }

    /// The "folders" directly under `prefix`.
    pub async fn list_folders(&self, prefix: &Path) -> Result<Vec<Path>> {
        self.counters.lists.fetch_add(1, Ordering::Relaxed);
        match self.inner.list_with_delimiter(Some(prefix)).await {
            Ok(l) => Ok(l.common_prefixes),
            // A local folder that does not exist yet has nothing in it.
            Err(object_store::Error::NotFound { .. }) => Ok(Vec::new()),
            Err(e) => Err(self.failed(prefix, "LIST", e)),
        }
    }

    /// The object at `path`, unless it is missing or larger than `max_bytes` (not read then).
    pub async fn get(&self, path: &Path, max_bytes: u64) -> Result<Got> {
        self.counters.gets.fetch_add(1, Ordering::Relaxed);
        let got = match self.inner.get(path).await {
            Ok(g) => g,
            Err(object_store::Error::NotFound { .. }) => return Ok(Got::Missing),
            Err(e) => return Err(self.failed(path, "GET", e)),
        };
        if got.meta.size > max_bytes {
            return Ok(Got::TooLarge(got.meta.size));
        }
        Ok(Got::Found(got.bytes().await.map_err(|e| self.failed(path, "GET", e))?))
    }

    /// Creates `path` only if no object is there (the store's conditional create).
    pub async fn create(&self, path: &Path, bytes: Bytes) -> Result<Created> {
        self.counters.puts.fetch_add(1, Ordering::Relaxed);
        let opts = PutOptions { mode: PutMode::Create, ..Default::default() };
        match self.inner.put_opts(path, PutPayload::from(bytes), opts).await {
            Ok(_) => Ok(Created::Created),
            Err(object_store::Error::AlreadyExists { .. }) => {
                self.counters.lost_creates.fetch_add(1, Ordering::Relaxed);
                Ok(Created::Exists)
            }
            Err(source @ (object_store::Error::NotImplemented { .. } | object_store::Error::NotSupported { .. })) => {
                self.counters.errors.fetch_add(1, Ordering::Relaxed);
                Err(Error::NoConditionalCreate { object: self.url(path), source })
            }
            Err(e) => Err(self.failed(path, "PUT", e)),
        }
    }

    /// Deletes `path`; one that is already gone is no error.
    pub async fn delete(&self, path: &Path) -> Result<()> {
        self.counters.deletes.fetch_add(1, Ordering::Relaxed);
        match self.inner.delete(path).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.failed(path, "DELETE", e)),
        }
    }
}
