//! `CheckpointService`: a run's checkpoints over gRPC. The server reads a checkpoints root in the
//! `crowdnav-checkpoint` layout; [`pull`] rebuilds the same layout on the client, so
//! `crowdnav_checkpoint::load` accepts what it wrote.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use crowdnav_checkpoint::{MANIFEST_FILE, Manifest};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::conn::{ClientOptions, connect};
use crate::pb::checkpoint_piece::Piece;
use crate::pb::checkpoint_service_client::CheckpointServiceClient;
use crate::pb::checkpoint_service_server::CheckpointService;
use crate::pb::{
    CheckpointInfo, CheckpointPiece, FileChunk, FileDigest, GetCheckpointRequest, ListCheckpointsRequest, ListCheckpointsResponse, WatchCheckpointsRequest,
};
use crate::server::{Stop, stopped};

/// File data per message: far below tonic's default 4 MiB message limit.
const CHUNK_BYTES: usize = 1 << 20;

/// The server side, on one checkpoints root.
pub(crate) struct CheckpointServer {
    pub(crate) root: PathBuf,
    pub(crate) watch_interval: Duration,
    pub(crate) stop: Stop,
}

/// Describes checkpoint `dir`. The digests of the manifest's files are the manifest's own, not
/// recomputed, so a file damaged on the server's disk fails the client's check.
fn describe(dir: &Path, manifest: &Manifest) -> anyhow::Result<CheckpointInfo> {
    let manifest_bytes = std::fs::read(dir.join(MANIFEST_FILE)).with_context(|| format!("cannot read {}/{MANIFEST_FILE}", dir.display()))?;
    let mut files = vec![FileDigest { name: MANIFEST_FILE.into(), sha256: crowdnav_checkpoint::hex(&manifest_bytes), size: manifest_bytes.len() as u64 }];
    for (name, sha256) in &manifest.files {
        let size = std::fs::metadata(dir.join(name)).with_context(|| format!("{}/{name} is listed in the manifest but unreadable", dir.display()))?.len();
        files.push(FileDigest { name: name.clone(), sha256: sha256.clone(), size });
    }
    Ok(CheckpointInfo {
        version: manifest.counters.version,
        env_steps: manifest.counters.env_steps,
        episodes: manifest.counters.episodes,
        network: manifest.network.clone(),
        spatial_width: manifest.spatial_width as u32,
        created_unix_s: manifest.created_unix_s,
        files,
    })
}

/// Describes checkpoints (from `crowdnav_checkpoint::list`), skipping, with a warning, any that
/// cannot be served.
fn describe_each(found: Vec<(PathBuf, Manifest)>) -> Vec<CheckpointInfo> {
    found
        .into_iter()
        .filter_map(|(dir, manifest)| describe(&dir, &manifest).map_err(|e| tracing::warn!("not serving checkpoint {}: {e:#}", dir.display())).ok())
        .collect()
}

/// Runs blocking file-system work off the async workers.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> anyhow::Result<T> + Send + 'static) -> Result<T, Status> {
    match tokio::task::spawn_blocking(f).await {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(Status::internal(format!("{e:#}"))),
        Err(e) => Err(Status::internal(format!("checkpoint task failed: {e}"))),
    }
}

/// Streams the files of `info` from `dir`, in header order.
async fn send_files(dir: PathBuf, info: CheckpointInfo, tx: mpsc::Sender<Result<CheckpointPiece, Status>>) {
    let piece = |p: Piece| Ok(CheckpointPiece { piece: Some(p) });
    if tx.send(piece(Piece::Header(info.clone()))).await.is_err() {
        return;
    }
    for file in &info.files {
        let path = dir.join(&file.name);
        let mut f = match tokio::fs::File::open(&path).await {
            Ok(f) => f,
            Err(e) => {
                let _ = tx.send(Err(Status::data_loss(format!("cannot open {}: {e}", path.display())))).await;
                return;
            }
        };
        let mut offset = 0u64;
        loop {
            let mut buf = vec![0u8; CHUNK_BYTES];
            let n = match f.read(&mut buf).await {
                Ok(0) => break,
                Ok(n) => n,
                Err(e) => {
                    let _ = tx.send(Err(Status::data_loss(format!("cannot read {}: {e}", path.display())))).await;
                    return;
                }
            };
            buf.truncate(n);
            let chunk = FileChunk { name: file.name.clone(), offset, data: buf.into() };
            if tx.send(piece(Piece::Chunk(chunk))).await.is_err() {
                return;
            }
            offset += n as u64;
        }
    }
}

type Pieces = ReceiverStream<Result<CheckpointPiece, Status>>;
type Infos = ReceiverStream<Result<CheckpointInfo, Status>>;

#[tonic::async_trait]
impl CheckpointService for CheckpointServer {
    async fn list(&self, _: Request<ListCheckpointsRequest>) -> Result<Response<ListCheckpointsResponse>, Status> {
        let root = self.root.clone();
        let (checkpoints, latest) = blocking(move || {
            let p = crowdnav_checkpoint::published(&root)?;
            Ok((describe_each(p.checkpoints), p.latest))
        })
        .await?;
        Ok(Response::new(ListCheckpointsResponse { checkpoints, latest }))
    }

    type GetStream = Pieces;

    async fn get(&self, request: Request<GetCheckpointRequest>) -> Result<Response<Pieces>, Status> {
        let root = self.root.clone();
        let version = request.into_inner().version;
        // Ok(None): there is no such checkpoint; an error: there is one, but it cannot be served.
        let found = blocking(move || {
            let Some(version) = version.or_else(|| crowdnav_checkpoint::latest_version(&root)) else { return Ok(None) };
            match crowdnav_checkpoint::read_manifest(&root.join(crowdnav_checkpoint::dir_name(version))) {
                Ok((dir, manifest)) => Ok(Some((dir.clone(), describe(&dir, &manifest)?))),
                Err(_) => Ok(None),
            }
        })
        .await
        .map_err(|s| Status::data_loss(s.message()))?;
        let (dir, info) = found.ok_or_else(|| match version {
            Some(v) => Status::not_found(format!("no checkpoint of version {v}")),
            None => Status::not_found("no checkpoint yet"),
        })?;
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(send_files(dir, info, tx));
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type WatchStream = Infos;

    async fn watch(&self, request: Request<WatchCheckpointsRequest>) -> Result<Response<Infos>, Status> {
        let after = request.into_inner().after_version;
        let (root, interval, mut stop) = (self.root.clone(), self.watch_interval, self.stop.clone());
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            let mut last = after;
            let mut first = true;
            loop {
                let (r, seen, only_latest) = (root.clone(), last, first && after.is_none());
                // A version counts once `latest` has reached it: its directory is complete then.
                let found = blocking(move || {
                    let mut fresh: Vec<(PathBuf, Manifest)> =
                        crowdnav_checkpoint::published(&r)?.checkpoints.into_iter().filter(|(_, m)| seen.is_none_or(|s| m.counters.version > s)).collect();
                    if only_latest {
                        fresh = fresh.pop().into_iter().collect();
                    }
                    Ok(describe_each(fresh))
                })
                .await;
                let fresh = match found {
                    Ok(f) => f,
                    Err(status) => {
                        let _ = tx.send(Err(status)).await;
                        return;
                    }
                };
                first = false;
                for info in fresh {
                    last = Some(info.version);
                    if tx.send(Ok(info)).await.is_err() {
                        return;
                    }
                }
                tokio::select! {
                    _ = tokio::time::sleep(interval) => {}
                    _ = tx.closed() => return,
                    _ = stopped(&mut stop) => return,
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}

async fn client(url: &str, opts: &ClientOptions) -> anyhow::Result<CheckpointServiceClient<crate::conn::Conn>> {
    Ok(CheckpointServiceClient::new(connect(url, opts).await?))
}

/// The server's checkpoints (oldest first) and the version its `latest` names.
pub async fn list(url: &str, opts: &ClientOptions) -> anyhow::Result<ListCheckpointsResponse> {
    let response = client(url, opts).await?.list(ListCheckpointsRequest {}).await.with_context(|| format!("{url}: List"))?;
    Ok(response.into_inner())
}

/// A stream of checkpoints as they appear on the server: every version above `after`, or, with
/// None, the current latest and then each new one. Read it with `.message().await`.
pub async fn watch(url: &str, after: Option<u64>, opts: &ClientOptions) -> anyhow::Result<Streaming<CheckpointInfo>> {
    let request = WatchCheckpointsRequest { after_version: after };
    Ok(client(url, opts).await?.watch(request).await.with_context(|| format!("{url}: Watch"))?.into_inner())
}

/// Downloads checkpoint `version` (None: the server's latest) into the checkpoints root
/// `out_root`, as `out_root/<version>/` with `out_root/latest` pointing at it, and returns that
/// directory. Every file's size and sha256 are checked against the header (which carries the
/// manifest's digests) before the directory is renamed into place, so a damaged or truncated
/// transfer leaves nothing behind.
pub async fn pull(url: &str, version: Option<u64>, out_root: &Path, opts: &ClientOptions) -> anyhow::Result<PathBuf> {
    let mut stream = client(url, opts).await?.get(GetCheckpointRequest { version }).await.with_context(|| format!("{url}: Get"))?.into_inner();
    let header = match stream.message().await.with_context(|| format!("{url}: Get"))? {
        Some(CheckpointPiece { piece: Some(Piece::Header(h)) }) => h,
        _ => anyhow::bail!("{url}: the checkpoint stream did not start with a header"),
    };
    check_header(&header)?;
    let name = crowdnav_checkpoint::dir_name(header.version);
    let tmp = crowdnav_checkpoint::begin(out_root, &name)?;
    match receive(&mut stream, &header, &tmp).await {
        Ok(()) => crowdnav_checkpoint::commit(out_root, &tmp, &name),
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e.context(format!("{url}: checkpoint {}", header.version)))
        }
    }
}

/// File names must be plain names (the server may not write outside the directory), unique, and
/// include the manifest.
fn check_header(header: &CheckpointInfo) -> anyhow::Result<()> {
    let mut seen = HashSet::new();
    for f in &header.files {
        let plain = !f.name.is_empty() && !f.name.starts_with('.') && !f.name.contains(['/', '\\']);
        anyhow::ensure!(plain, "the server sent a bad file name `{}`", f.name);
        anyhow::ensure!(seen.insert(f.name.as_str()), "the server listed `{}` twice", f.name);
    }
    anyhow::ensure!(seen.contains(MANIFEST_FILE), "the server sent no {MANIFEST_FILE}");
    Ok(())
}

/// Writes the chunks into `dir` and verifies every file, then the manifest against the header.
async fn receive(stream: &mut Streaming<CheckpointPiece>, header: &CheckpointInfo, dir: &Path) -> anyhow::Result<()> {
    let mut written = vec![0u64; header.files.len()];
    let mut open: Vec<Option<tokio::fs::File>> = header.files.iter().map(|_| None).collect();
    while let Some(piece) = stream.message().await? {
        let Some(Piece::Chunk(chunk)) = piece.piece else { anyhow::bail!("a second header in the stream") };
        let i = header.files.iter().position(|f| f.name == chunk.name).with_context(|| format!("a chunk of unlisted file `{}`", chunk.name))?;
        let want = &header.files[i];
        anyhow::ensure!(chunk.offset == written[i], "{}: chunk at offset {}, expected {}", want.name, chunk.offset, written[i]);
        let end = written[i] + chunk.data.len() as u64;
        anyhow::ensure!(end <= want.size, "{}: more than the announced {} bytes", want.name, want.size);
        if open[i].is_none() {
            open[i] = Some(tokio::fs::File::create(dir.join(&want.name)).await?);
        }
        open[i].as_mut().expect("opened above").write_all(&chunk.data).await?;
        written[i] = end;
    }
    for (i, want) in header.files.iter().enumerate() {
        anyhow::ensure!(written[i] == want.size, "{}: {} of {} bytes arrived", want.name, written[i], want.size);
        let file = match open[i].take() {
            Some(f) => f,
            None => tokio::fs::File::create(dir.join(&want.name)).await?,
        };
        file.sync_all().await?;
        drop(file);
        // Hash what is on disk: exactly the bytes `load` will read.
        let on_disk = tokio::fs::read(dir.join(&want.name)).await?;
        anyhow::ensure!(
            crowdnav_checkpoint::hex(&on_disk) == want.sha256,
            "{}: sha256 does not match the manifest's (damaged on the server or in transit)",
            want.name
        );
    }
    let (_, manifest) = crowdnav_checkpoint::read_manifest(dir)?;
    anyhow::ensure!(
        manifest.counters.version == header.version,
        "the manifest is of version {}, the header says {}",
        manifest.counters.version,
        header.version
    );
    for (name, sha256) in &manifest.files {
        let listed = header.files.iter().any(|f| &f.name == name && &f.sha256 == sha256);
        anyhow::ensure!(listed, "{name}: the manifest and the header disagree");
    }
    Ok(())
}
