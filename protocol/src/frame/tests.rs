//! The frames' tests: messages round-trip across any split, a cancelled read loses no
//! bytes, altered, oversized and truncated frames are errors, never a panic.

use super::*;
use crate::canonical::tile_from_canonical;
use crate::handshake::{noise_pair_for_tests, AuthKey};
use crate::message::{Bytes, TileResult, WorkerMsg};
use kugel_shared::image::{Pixel, Tile, TileImage};

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

fn pair<A, B>(a: A, b: B) -> (Connection<A>, Connection<B>)
where
    A: AsyncRead + AsyncWrite + Unpin,
    B: AsyncRead + AsyncWrite + Unpin,
{
    let key = AuthKey::from_token(&crate::handshake::random_token()).unwrap();
    let (ni, nr) = noise_pair_for_tests(&key);
    let mut x = Connection::new(a, ni);
    let mut y = Connection::new(b, nr);
    x.set_max_frame(MAX_FRAME);
    y.set_max_frame(MAX_FRAME);
    (x, y)
}

#[test]
fn frames_round_trip_across_arbitrary_splits_and_large_messages_are_chunked() {
    rt().block_on(async {
        let (a, b) = tokio::io::duplex(7); // a tiny pipe forces partial reads
        let (mut tx, mut rx) = pair(a, b);
        let tile = Tile {
            x0: 1,
            y0: 2,
            width: 3,
            height: 1,
        };
        let image = TileImage {
            tile,
            pixels: vec![
                Pixel {
                    rgba: [0.5, 1.0, 2.0, 0.25],
                    error: 1e-6
                };
                3
            ],
        };
        assert_eq!(tile_from_canonical(&image.canonical_bytes()), Some(image.clone()));
        assert_eq!(tile_from_canonical(&image.canonical_bytes()[..30]), None);
        let small = WorkerMsg::Result(TileResult {
            job_id: [7; 16],
            index: 5,
            hash: [1; 32],
            canonical: Bytes(image.canonical_bytes()),
        });
        // Larger than several Noise messages.
        let big = WorkerMsg::Result(TileResult {
            job_id: [7; 16],
            index: 6,
            hash: [2; 32],
            canonical: Bytes((0..300_000u32).map(|i| i as u8).collect()),
        });
        let sent = vec![small.clone(), big.clone(), small.clone()];
        let writer = tokio::spawn(async move {
            for m in &sent {
                tx.write_frame(m).unwrap();
            }
            tx.flush().await.unwrap();
        });
        for m in [small.clone(), big, small] {
            assert_eq!(rx.read_frame::<WorkerMsg>().await.unwrap(), Some(m));
        }
        writer.await.unwrap();
        assert_eq!(rx.read_frame::<WorkerMsg>().await.unwrap(), None);
    });
}

#[test]
fn a_frame_written_in_parts_is_the_frame_of_the_whole_message() {
    rt().block_on(async {
        for (head_len, tail_len) in [
            (0, 0),
            (3, 0),
            (0, 10),
            (5, MAX_CHUNK - 9),
            (5, MAX_CHUNK - 8),
            (70_000, 200_000),
            (9, 3 * MAX_CHUNK + 1),
        ] {
            let (a, b) = tokio::io::duplex(1 << 16);
            let (mut tx, mut rx) = pair(a, b);
            let head: Vec<u8> = (0..head_len).map(|i| (i % 13) as u8).collect();
            let tail: Vec<u8> = (0..tail_len).map(|i| (i % 251) as u8).collect();
            let reader = tokio::spawn(async move {
                let f = rx.read_raw_frame().await.unwrap().unwrap();
                f.payload().to_vec()
            });
            tx.write_frame_parts(&head, &tail).unwrap();
            tx.flush().await.unwrap();
            let got = reader.await.unwrap();
            assert_eq!(got.len(), head_len + tail_len);
            assert_eq!(&got[..head_len], &head[..]);
            assert_eq!(&got[head_len..], &tail[..], "{head_len} + {tail_len}");
        }
    });
}

#[test]
fn a_read_cancelled_midway_loses_no_bytes() {
    rt().block_on(async {
        let (mut a, b) = tokio::io::duplex(64);
        let (mut tx, mut rx) = pair(tokio::io::duplex(1).0, b);
        tx.write_frame(&WorkerMsg::Request { max: 3 }).unwrap();
        let bytes = tx.wbuf[..tx.wlen].to_vec();
        // Half a frame, then a read that is cancelled, then the rest.
        a.write_all(&bytes[..3]).await.unwrap();
        let r = tokio::time::timeout(std::time::Duration::from_millis(20), rx.read_frame::<WorkerMsg>()).await;
        assert!(r.is_err(), "the frame is incomplete, so the read must still be waiting");
        a.write_all(&bytes[3..]).await.unwrap();
        assert_eq!(
            rx.read_frame::<WorkerMsg>().await.unwrap(),
            Some(WorkerMsg::Request { max: 3 })
        );
    });
}

#[test]
fn an_altered_byte_fails_authentication() {
    rt().block_on(async {
        let (mut a, b) = tokio::io::duplex(1 << 16);
        let (mut tx, mut rx) = pair(tokio::io::duplex(1).0, b);
        tx.write_frame(&WorkerMsg::Request { max: 3 }).unwrap();
        let mut bytes = tx.wbuf[..tx.wlen].to_vec();
        bytes[4] ^= 1;
        a.write_all(&bytes).await.unwrap();
        let err = rx.read_frame::<WorkerMsg>().await.unwrap_err();
        assert!(matches!(err, ProtocolError::Tampered(_)), "{err}");
    });
}

#[test]
fn oversized_length_is_refused_before_allocation() {
    rt().block_on(async {
        let (mut a, b) = tokio::io::duplex(1 << 16);
        let (mut tx, mut rx) = pair(tokio::io::duplex(1).0, b);
        // A frame that claims 4 GiB, in a single (authentic) chunk.
        tx.out_plain.clear();
        let chunk = u32::MAX.to_le_bytes();
        let mut wire = vec![0u8; 2 + 4 + TAG_LEN];
        wire[..2].copy_from_slice(&((4 + TAG_LEN) as u16).to_le_bytes());
        tx.noise.write_message(&chunk, &mut wire[2..]).unwrap();
        a.write_all(&wire).await.unwrap();
        let err = rx.read_frame::<WorkerMsg>().await.unwrap_err();
        assert!(
            matches!(
                err,
                ProtocolError::Oversized {
                    len: u32::MAX,
                    limit: MAX_FRAME
                }
            ),
            "{err}"
        );
        assert!(rx.plain.capacity() < 1 << 17, "buffer grew to {}", rx.plain.capacity());
    });
}

#[test]
fn eof_inside_a_frame_is_an_error_and_between_frames_is_not() {
    rt().block_on(async {
        let (mut a, b) = tokio::io::duplex(64);
        let (_, mut rx) = pair(tokio::io::duplex(1).0, b);
        a.write_all(&[40, 0, 1, 2]).await.unwrap();
        drop(a);
        let err = rx.read_frame::<WorkerMsg>().await.unwrap_err();
        assert!(matches!(err, ProtocolError::Truncated { have: 4, .. }), "{err}");
    });
}
