//! The live view's promise to a client already connected: a channel the bridge makes
//! later (the first message of a joint that starts after the client) can be subscribed
//! the moment it is advertised. A Foxglove client subscribes as soon as it reads the
//! advertisement; if the server refused that ("Unknown channel ID"), the client would
//! show the topic and never get a sample of it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use foxglove::{Context, RawChannel, WebSocketServer};
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, http::HeaderValue};

const CHANNELS: usize = 400;

#[test]
fn every_channel_made_while_a_client_is_connected_can_be_subscribed_at_once() {
    let ctx = Context::new();
    let server = WebSocketServer::new()
        .context(&ctx)
        .bind("127.0.0.1", 0)
        .start_blocking()
        .expect("the server starts on loopback");
    let mut request = format!("ws://127.0.0.1:{}", server.port())
        .into_client_request()
        .expect("a request");
    request.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        HeaderValue::from_static("foxglove.sdk.v1"),
    );
    let (mut ws, _) = tungstenite::connect(request).expect("the client connects");
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
        s.set_read_timeout(Some(Duration::from_millis(50)))
            .expect("a read timeout");
    }

    // One thread makes the channels one after another while the client is connected and
    // logs to every channel made so far, so a subscribed channel soon carries data.
    let done = Arc::new(AtomicBool::new(false));
    let maker = {
        let ctx = ctx.clone();
        let done = done.clone();
        std::thread::spawn(move || {
            let mut channels: Vec<Arc<RawChannel>> = Vec::with_capacity(CHANNELS);
            let deadline = Instant::now() + Duration::from_secs(60);
            while !done.load(Ordering::Relaxed) && Instant::now() < deadline {
                if channels.len() < CHANNELS {
                    let topic = format!("/made/{}", channels.len());
                    let channel = ctx
                        .channel_builder(topic.as_str())
                        .message_encoding("json")
                        .build_raw()
                        .expect("a channel");
                    channels.push(channel);
                }
                for c in &channels {
                    c.log(b"{}");
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            channels.len()
        })
    };

    let mut subscription_of_channel: HashMap<u64, u32> = HashMap::new();
    let mut with_data: HashSet<u32> = HashSet::new();
    let mut refused: Vec<String> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    while Instant::now() < deadline
        && (subscription_of_channel.len() < CHANNELS || with_data.len() < CHANNELS)
    {
        let message = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(e) => panic!("the connection failed: {e}"),
        };
        match message {
            Message::Text(text) => {
                let doc: serde_json::Value = serde_json::from_str(&text).expect("JSON");
                match doc["op"].as_str() {
                    Some("advertise") => {
                        let mut subscriptions = Vec::new();
                        for channel in doc["channels"].as_array().expect("channels") {
                            let id = channel["id"].as_u64().expect("a channel id");
                            let sub = u32::try_from(subscription_of_channel.len()).unwrap();
                            if subscription_of_channel.insert(id, sub).is_none() {
                                subscriptions.push(serde_json::json!({"id": sub, "channelId": id}));
                            }
                        }
                        let subscribe =
                            serde_json::json!({"op": "subscribe", "subscriptions": subscriptions});
                        ws.send(Message::text(subscribe.to_string()))
                            .expect("the subscription is sent");
                    }
                    Some("status") => refused.push(doc["message"].to_string()),
                    _ => {}
                }
            }
            Message::Binary(data) if data.len() >= 5 && data[0] == 1 => {
                with_data.insert(u32::from_le_bytes([data[1], data[2], data[3], data[4]]));
            }
            _ => {}
        }
    }
    done.store(true, Ordering::Relaxed);
    let made = maker.join().expect("the maker thread");
    assert_eq!(made, CHANNELS);
    assert!(refused.is_empty(), "the server refused: {refused:?}");
    assert_eq!(subscription_of_channel.len(), CHANNELS, "advertised");
    assert_eq!(
        with_data.len(),
        CHANNELS,
        "channels whose subscription carried data"
    );
    let _ = server.stop();
}
