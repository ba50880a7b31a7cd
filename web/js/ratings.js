// Blinded rating: the rater's sessions of replays under random ids; scores 0–10; closing a
// session reveals the policies.
import { api } from "./api.js";
import { t } from "./i18n.js";
import { showScreen, toast } from "./ui.js";

const $ = (id) => document.getElementById(id);
let bound = false;

export async function showRatings() {
  showScreen("ratings");
  if (!bound) {
    bound = true;
    $("rating-new").addEventListener("submit", async (event) => {
      event.preventDefault();
      $("rating-new-error").textContent = "";
      try {
        const session = await api("POST", "/ratings/sessions", { body: { size: Number($("rating-size").value) } });
        location.hash = `#/ratings/${session.id}`;
      } catch (error) {
        $("rating-new-error").textContent = error.fields["body.size"] || error.message;
      }
    });
    $("rating-close").addEventListener("click", closeSession);
  }
  const sessions = await api("GET", "/ratings/sessions");
  $("rating-sessions").replaceChildren(...(sessions.length ? sessions.map((s) => {
    const item = document.createElement("li");
    const link = document.createElement("a");
    link.href = `#/ratings/${s.id}`;
    link.textContent = `${new Date(s.created_at).toLocaleString()}: ${s.state}, ${t("ratings.progress", { scored: s.scored, total: s.items })}`;
    item.append(link);
    return item;
  }) : [Object.assign(document.createElement("li"), { textContent: t("ratings.none") })]));
}

let session = null;

export async function showRating(sessionId) {
  showScreen("rating");
  session = await api("GET", `/ratings/sessions/${encodeURIComponent(sessionId)}`);
  render();
}

function render() {
  const closed = session.state === "closed";
  const scored = session.items.filter((i) => i.score !== null).length;
  $("rating-progress").textContent = closed ? t("ratings.closed") : t("ratings.progress", { scored, total: session.items.length });
  $("rating-close").hidden = closed;
  $("rating-close-error").textContent = "";
  $("rating-items").replaceChildren(...session.items.map((item) => itemView(item, closed)));
}

function itemView(item, closed) {
  const n = item.position + 1;
  const li = document.createElement("li");
  li.className = "card rating-item";
  li.dataset.item = item.id;
  const heading = document.createElement("h2");
  heading.textContent = t("ratings.item", { n });
  const video = document.createElement("video");
  Object.assign(video, { src: `${item.video}`, controls: true, preload: "metadata", muted: true, width: 256, height: 256 });
  video.setAttribute("aria-label", t("ratings.item", { n }));
  const form = document.createElement("form");
  form.className = "row";
  const scoreId = `score-${item.id}`;
  const commentId = `comment-${item.id}`;
  const scoreLabel = Object.assign(document.createElement("label"), { htmlFor: scoreId, textContent: t("ratings.score") });
  const score = Object.assign(document.createElement("input"), { id: scoreId, name: "score", type: "number", min: 0,
    max: 10, step: 1, required: true, value: item.score ?? "", disabled: closed });
  const commentLabel = Object.assign(document.createElement("label"), { htmlFor: commentId, textContent: t("ratings.comment") });
  const comment = Object.assign(document.createElement("input"), { id: commentId, name: "comment", type: "text",
    value: item.comment ?? "", disabled: closed, maxLength: 2000 });
  const save = Object.assign(document.createElement("button"), { type: "submit", textContent: t("ratings.save"), hidden: closed });
  const status = Object.assign(document.createElement("p"), { className: "field-error" });
  status.setAttribute("role", "status");
  form.append(scoreLabel, score, commentLabel, comment, save, status);
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    status.textContent = "";
    try {
      session = await api("PUT", `/ratings/sessions/${session.id}/items/${item.id}`,
                          { body: { score: Number(score.value), comment: comment.value || null } });
      toast(`${t("ratings.item", { n })}: ${t("ratings.saved")}`);
      render();
    } catch (error) {
      status.textContent = error.fields["body.score"] || error.message;
    }
  });
  li.append(heading, video, form);
  if (item.revealed) {
    const revealed = document.createElement("p");
    revealed.className = "revealed";
    revealed.textContent = t("ratings.revealed", { policy: item.revealed.policy, scan: item.revealed.scan_id });
    li.append(revealed);
  }
  return li;
}

async function closeSession() {
  try {
    session = await api("POST", `/ratings/sessions/${session.id}/close`);
    render();
  } catch (error) {
    $("rating-close-error").textContent = error.message;
  }
}
