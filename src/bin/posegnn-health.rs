//! `posegnn-health`: asks a server's grpc.health.v1 service whether it is serving; exit status 0
//! when it is, 1 otherwise. Built for container health checks (the runtime image cannot
//! download `grpc_health_probe`).

use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

/// Check a posegnn-server (or any gRPC server) for SERVING.
#[derive(Parser)]
#[command(version, about)]
struct Args {
    /// Server address, host:port (or a URL).
    #[arg(long, default_value = "127.0.0.1:50051")]
    addr: String,
    /// Service to ask about; empty means the whole server.
    #[arg(long, default_value = "")]
    service: String,
    /// Give up after this many milliseconds (connect and answer together).
    #[arg(long, default_value_t = 1000)]
    timeout_ms: u64,
    #[command(flatten)]
    tls: posegnn::cli::ClientTlsArgs,
}

async fn check(a: &Args) -> Result<i32, String> {
    let channel = a
        .tls
        .tls()
        .endpoint(&a.addr)
        .map_err(|e| format!("bad address or TLS files ({}): {e}", a.addr))?
        .connect()
        .await
        .map_err(|e| format!("cannot connect to {}: {e}", a.addr))?;
    let answer = HealthClient::new(channel)
        .check(HealthCheckRequest {
            service: a.service.clone(),
        })
        .await
        .map_err(|s| format!("health check failed: {} {}", s.code(), s.message()))?;
    Ok(answer.into_inner().status)
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> ExitCode {
    let a = Args::parse();
    let limit = Duration::from_millis(a.timeout_ms);
    let outcome = match tokio::time::timeout(limit, check(&a)).await {
        Ok(r) => r,
        Err(_) => Err(format!("no answer within {} ms", a.timeout_ms)),
    };
    match outcome {
        Ok(status) => {
            let name = tonic_health::pb::health_check_response::ServingStatus::try_from(status)
                .map_or("UNKNOWN", |s| s.as_str_name());
            println!("{name}");
            if status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32 {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            }
        }
        Err(e) => {
            eprintln!("posegnn-health: {e}");
            ExitCode::FAILURE
        }
    }
}
