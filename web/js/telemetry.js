// The live stream (WS /api/v1/telemetry): events carry sequence numbers and are replayed on
// reconnect (?since=), frames are the newest only. The socket reconnects by itself after a
// drop, with a growing pause (0.5 s … 5 s).

export class Telemetry {
  constructor({ onEvent, onFrame, onStatus }) {
    Object.assign(this, { onEvent, onFrame, onStatus });
    this.lastSeq = null;
    this.pause = 500;
    this.closed = false;
    this.connect();
  }

  connect() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const since = this.lastSeq === null ? "" : `?since=${this.lastSeq}`;
    this.socket = new WebSocket(`${scheme}://${location.host}/api/v1/telemetry${since}`);
    this.socket.addEventListener("open", () => {
      this.pause = 500;
      this.onStatus("open");
    });
    this.socket.addEventListener("message", (message) => {
      const data = JSON.parse(message.data);
      if (data.type === "event") {
        if (this.lastSeq !== null && data.seq <= this.lastSeq) return; // already seen
        this.lastSeq = data.seq;
        this.onEvent(data);
      } else if (data.type === "frame") {
        this.onFrame(data);
      } else if (data.type === "hello" && this.lastSeq === null) {
        this.lastSeq = data.seq;
      }
    });
    this.socket.addEventListener("close", () => {
      if (this.closed) return;
      this.onStatus("closed");
      setTimeout(() => this.connect(), this.pause);
      this.pause = Math.min(this.pause * 2, 5000);
    });
  }

  close() {
    this.closed = true;
    this.socket.close();
  }
}
