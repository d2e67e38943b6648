//! TLS and mutual TLS: the real server with certificates generated at test time (rcgen), called
//! through tonic's TLS client (rustls with ring).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use handmodel::client::{BearerAuth, Clients};
use handmodel::config::ServeConfig;
use handmodel::proto;
use handmodel::startup::Application;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose,
};
use tonic::Code;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};
use tonic_types::StatusExt;

/// A certificate authority that signs leaf certificates.
struct Ca {
    pem: String,
    issuer: Issuer<'static, KeyPair>,
}

impl Ca {
    fn new(name: &str) -> Ca {
        let mut params = CertificateParams::new(Vec::<String>::new()).expect("CA params");
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        params.distinguished_name.push(DnType::CommonName, name);
        let key = KeyPair::generate().expect("CA key");
        let cert = params.self_signed(&key).expect("CA certificate");
        Ca {
            pem: cert.pem(),
            issuer: Issuer::new(params, key),
        }
    }

    /// A leaf certificate for `names` with one extended key usage: (certificate PEM, key PEM).
    fn leaf(&self, names: &[&str], usage: ExtendedKeyUsagePurpose) -> (String, String) {
        let names: Vec<String> = names.iter().map(|n| (*n).to_owned()).collect();
        let mut params = CertificateParams::new(names.clone()).expect("leaf params");
        params
            .distinguished_name
            .push(DnType::CommonName, names.first().cloned().unwrap_or_default());
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        params.extended_key_usages = vec![usage];
        let key = KeyPair::generate().expect("leaf key");
        let cert = params.signed_by(&key, &self.issuer).expect("leaf certificate");
        (cert.pem(), key.serialize_pem())
    }
}

struct Server {
    addr: SocketAddr,
    key: String,
    _dir: tempfile::TempDir,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<Result<(), handmodel::startup::StartupError>>>,
}

impl Server {
    /// Serves TLS with a certificate of `ca` for localhost; with `client_ca`, requires client
    /// certificates signed by it.
    async fn start(ca: &Ca, client_ca: Option<&Ca>) -> Server {
        let dir = tempfile::tempdir().expect("temp dir");
        let write = |name: &str, text: &str| -> PathBuf {
            let path = dir.path().join(name);
            std::fs::write(&path, text).expect("write PEM");
            path
        };
        let (cert, key) = ca.leaf(&["localhost", "127.0.0.1"], ExtendedKeyUsagePurpose::ServerAuth);
        let mut config = ServeConfig::for_tests(dir.path().join("tls.db"));
        config.tls_cert = Some(write("server.pem", &cert));
        config.tls_key = Some(write("server.key", &key));
        config.tls_client_ca = client_ca.map(|c| write("client-ca.pem", &c.pem));
        let key_file = config.key_file_path();
        let app = Application::build(config).await.expect("server builds");
        let api_key = std::fs::read_to_string(&key_file).expect("key file").trim().to_owned();
        let addr = app.addr;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(app.run_until(async {
            let _ = stopped.await;
        }));
        Server {
            addr,
            key: api_key,
            _dir: dir,
            stop: Some(stop),
            task: Some(task),
        }
    }

    async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(task) = self.task.take() {
            task.await.expect("joins").expect("the server exits cleanly");
        }
    }

    fn trusting(&self, ca: &Ca) -> ClientTlsConfig {
        ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(&ca.pem))
            .domain_name("localhost")
    }

    /// A TLS channel to 127.0.0.1 checked as "localhost", or why there is none.
    async fn connect(&self, tls: ClientTlsConfig) -> Result<Channel, tonic::transport::Error> {
        Channel::from_shared(format!("https://127.0.0.1:{}", self.addr.port()))
            .expect("uri")
            .tls_config(tls)?
            .connect()
            .await
    }

    fn clients(&self, channel: Channel) -> Clients {
        Clients::new(channel, BearerAuth::new(&self.key).expect("header-safe key"), 16 << 20)
    }
}

/// A call that must fail below the service: the connection or the TLS handshake, never an
/// answer of the handmodel service (which carries an ErrorInfo). `why`: a fragment of the TLS
/// error expected (rustls' name for it), when there is one to expect.
async fn assert_no_service(
    server: &Server,
    connected: Result<Channel, tonic::transport::Error>,
    case: &str,
    why: Option<&str>,
) {
    let error = match connected {
        Err(e) => format!("{e:?}"),
        Ok(channel) => {
            let e = server
                .clients(channel)
                .patients
                .list_patients(proto::ListPatientsRequest {
                    page_size: 10,
                    page_token: String::new(),
                })
                .await
                .expect_err(&format!("{case}: the call must fail"));
            assert!(
                e.get_error_details().error_info().is_none(),
                "{case}: the service answered: {e:?}"
            );
            assert_ne!(e.code(), Code::Ok);
            format!("{e:?}")
        }
    };
    if let Some(why) = why {
        assert!(error.contains(why), "{case}: expected {why:?} in {error}");
    }
}

async fn list_and_get(server: &Server, channel: Channel) {
    let mut clients = server.clients(channel);
    let created = clients
        .patients
        .create_patient(proto::CreatePatientRequest {
            request_id: String::new(),
            patient: Some(proto::Patient {
                clinic_reference: "TLS-0001".to_owned(),
                ..Default::default()
            }),
        })
        .await
        .expect("create over TLS")
        .into_inner();
    let got = clients
        .patients
        .get_patient(proto::GetPatientRequest {
            name: created.name.clone(),
        })
        .await
        .expect("get over TLS")
        .into_inner();
    assert_eq!(got, created);
    let listed = clients
        .patients
        .list_patients(proto::ListPatientsRequest {
            page_size: 10,
            page_token: String::new(),
        })
        .await
        .expect("list over TLS")
        .into_inner();
    assert!(listed.patients.iter().any(|p| p.name == created.name));
}

#[tokio::test]
async fn tls_serves_trusting_clients_only() {
    let ca = Ca::new("handmodel test CA");
    let server = Server::start(&ca, None).await;

    let channel = server
        .connect(server.trusting(&ca))
        .await
        .expect("a client that trusts the CA connects");
    list_and_get(&server, channel).await;
    // An API key is still needed over TLS.
    let channel = server.connect(server.trusting(&ca)).await.unwrap();
    let e = proto::patient_service_client::PatientServiceClient::new(channel)
        .list_patients(proto::ListPatientsRequest {
            page_size: 10,
            page_token: String::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");

    // Plaintext HTTP/2 to the TLS port.
    let plain = Channel::from_shared(format!("http://127.0.0.1:{}", server.addr.port()))
        .unwrap()
        .connect()
        .await;
    assert_no_service(&server, plain, "plaintext", None).await;
    // TLS without trusting the CA (no roots at all), and trusting another CA.
    let untrusting = server.connect(ClientTlsConfig::new().domain_name("localhost")).await;
    assert_no_service(&server, untrusting, "no trusted CA", Some("UnknownIssuer")).await;
    let other = Ca::new("another CA");
    let wrong_ca = server.connect(server.trusting(&other)).await;
    assert_no_service(&server, wrong_ca, "another CA", Some("UnknownIssuer")).await;
    // The certificate is for localhost, not for another name.
    let wrong_name = server
        .connect(
            ClientTlsConfig::new()
                .ca_certificate(Certificate::from_pem(&ca.pem))
                .domain_name("example.com"),
        )
        .await;
    assert_no_service(&server, wrong_name, "another server name", Some("NotValidForName")).await;
    server.stop().await;
}

#[tokio::test]
async fn mutual_tls_requires_a_client_certificate_of_the_client_ca() {
    let ca = Ca::new("handmodel test CA");
    let server = Server::start(&ca, Some(&ca)).await;

    let without = server.connect(server.trusting(&ca)).await;
    assert_no_service(&server, without, "no client certificate", Some("CertificateRequired")).await;

    let rogue = Ca::new("rogue CA");
    let (cert, key) = rogue.leaf(&["clinic-client"], ExtendedKeyUsagePurpose::ClientAuth);
    let foreign = server
        .connect(server.trusting(&ca).identity(Identity::from_pem(cert, key)))
        .await;
    assert_no_service(
        &server,
        foreign,
        "a client certificate of another CA",
        Some("UnknownCA"),
    )
    .await;

    let (cert, key) = ca.leaf(&["clinic-client"], ExtendedKeyUsagePurpose::ClientAuth);
    let channel = server
        .connect(server.trusting(&ca).identity(Identity::from_pem(cert, key)))
        .await
        .expect("a client with a certificate of the client CA connects");
    list_and_get(&server, channel).await;
    server.stop().await;
}

/// The server refuses to start with unreadable TLS files rather than serving plaintext.
#[tokio::test]
async fn missing_tls_files_fail_the_start() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut config = ServeConfig::for_tests(dir.path().join("tls.db"));
    config.tls_cert = Some(dir.path().join("missing.pem"));
    config.tls_key = Some(dir.path().join("missing.key"));
    let e = Application::build(config).await.err().expect("the start fails");
    assert!(e.to_string().contains("missing.pem"), "{e}");
    assert!(
        !Path::new(&dir.path().join("tls.db")).exists(),
        "nothing was created: {e}"
    );
}
