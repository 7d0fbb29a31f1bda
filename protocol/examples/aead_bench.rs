//! Throughput of the Noise transport ciphers (snow with ring), 64 KiB messages.
fn main() {
    for name in [
        "Noise_NNpsk0_25519_ChaChaPoly_BLAKE2s",
        "Noise_NNpsk0_25519_AESGCM_BLAKE2s",
    ] {
        let psk = [7u8; 32];
        let p: snow::params::NoiseParams = name.parse().unwrap();
        let mut i = snow::Builder::new(p.clone())
            .psk(0, &psk)
            .unwrap()
            .build_initiator()
            .unwrap();
        let mut r = snow::Builder::new(p).psk(0, &psk).unwrap().build_responder().unwrap();
        let (mut a, mut b) = ([0u8; 1024], [0u8; 1024]);
        let n = i.write_message(&[], &mut a).unwrap();
        r.read_message(&a[..n], &mut b).unwrap();
        let n = r.write_message(&[], &mut a).unwrap();
        i.read_message(&a[..n], &mut b).unwrap();
        let (mut i, mut r) = (i.into_transport_mode().unwrap(), r.into_transport_mode().unwrap());
        let msg = vec![3u8; 65519];
        let mut ct = vec![0u8; 65535];
        let mut pt = vec![0u8; 65535];
        let count = 16384; // 1 GiB
        let t = std::time::Instant::now();
        for _ in 0..count {
            i.write_message(&msg, &mut ct).unwrap();
        }
        let enc = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        for _ in 0..count {
            let n = r.write_message(&msg, &mut ct).unwrap();
            i.read_message(&ct[..n], &mut pt).unwrap();
        }
        let both = t.elapsed().as_secs_f64();
        let gb = count as f64 * 65519.0 / 1e9;
        println!("{name}: seal {:.2} s/GB, seal+open {:.2} s/GB", enc / gb, both / gb);
    }
}
