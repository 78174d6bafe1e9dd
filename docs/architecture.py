"""Draws docs/architecture.png, the README's architecture picture: python docs/architecture.py"""
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

BOXES = {  # name: (x, y, w, h, text, colour)
    "cli": (0.2, 8.2, 3.2, 1.2, "stomax patch / run\n(upstream scripts)", "#dde7f7"),
    "use": (3.8, 8.2, 3.0, 1.2, "with stomax.use(model, ...)\n(your script)", "#dde7f7"),
    "bench": (7.2, 8.2, 3.2, 1.2, "stomax bench\nsample_molecules()", "#dde7f7"),
    "adapter": (0.2, 5.6, 4.6, 1.7, "adapter (one per upstream)\nrecognise model + checkout\npatch points, load_model\npolicies: before_step, shape_noise, first_step", "#f7ecd8"),
    "upstream": (0.2, 3.1, 4.6, 1.6, "upstream code, untouched\nEDM sample() -> sample_p_zs_given_zt\nGeoBFN forward(), UniGEM sample_bfn()", "#eeeeee"),
    "loop": (5.6, 5.6, 4.8, 1.7, "stomax/loop.py\nChain(model, sampler, noise, policies)\nstep()  and  sample() = steps over a grid", "#d9f0dd"),
    "hooks": (5.6, 3.1, 4.8, 1.6, "the three hooks (pluggy)\npredict_eps -> eps or Prediction(x0)\nschedule -> (mu_t, sigma_t)\nstep -> StepOutput(x_s, x0_hat)", "#d9f0dd"),
    "family": (5.6, 0.6, 4.8, 1.5, "samplers.py + family.py\nSampler: gamma rule, variance rule, T\nx_s = mu_s x0 + gamma eps + sqrt(var) z", "#f3dde0"),
    "net": (0.2, 0.6, 4.6, 1.5, "adapter hook methods\npredict_eps: the upstream network\nschedule: the upstream noise schedule", "#f7ecd8"),
}
ARROWS = [("cli", "adapter", "patches the class"), ("use", "adapter", ""), ("bench", "loop", "embedded, BFNs"),
          ("bench", "adapter", "EDM, UniGEM"), ("adapter", "upstream", "replaces its step / loop"),
          ("upstream", "loop", "patched step calls loop.step"), ("adapter", "loop", "Chain(...)"),
          ("loop", "hooks", "once per step"), ("hooks", "family", "step"), ("hooks", "net", "predict_eps, schedule")]


ROUTES = {("upstream", "loop"): ((4.8, 4.5), (5.6, 5.8)), ("hooks", "net"): ((5.6, 3.3), (4.8, 1.9))}


def centre(b, side):
    x, y, w, h = BOXES[b][:4]
    return {"top": (x + w / 2, y + h), "bottom": (x + w / 2, y), "left": (x, y + h / 2), "right": (x + w, y + h / 2)}[side]


def main(out=Path(__file__).with_name("architecture.png")):
    fig, ax = plt.subplots(figsize=(11, 10))
    ax.set_xlim(0, 10.6)
    ax.set_ylim(0.3, 9.7)
    ax.axis("off")
    for name, (x, y, w, h, text, colour) in BOXES.items():
        ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.05", fc=colour, ec="#444444"))
        ax.text(x + w / 2, y + h / 2, text, ha="center", va="center", fontsize=9.5, family="monospace")
    for a, b, label in ARROWS:
        ya, yb = BOXES[a][1], BOXES[b][1]
        if (a, b) in ROUTES:
            p, q = ROUTES[(a, b)]
        elif abs(ya - yb) < 0.1:
            p, q = (centre(a, "right"), centre(b, "left")) if BOXES[a][0] < BOXES[b][0] else (centre(a, "left"), centre(b, "right"))
        else:
            p, q = (centre(a, "bottom"), centre(b, "top")) if ya > yb else (centre(a, "top"), centre(b, "bottom"))
            if abs(p[0] - q[0]) > 1:  # diagonal: leave from the side
                p = centre(a, "right" if q[0] > p[0] else "left")
        ax.add_patch(FancyArrowPatch(p, q, arrowstyle="-|>", mutation_scale=14, color="#333333", lw=1.2))
        if label:
            ax.text((p[0] + q[0]) / 2 + 0.08, (p[1] + q[1]) / 2, label, fontsize=8.5, color="#224488")
    ax.set_title("stomax: every chain runs through one loop and three hooks", fontsize=12)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    print(out)


if __name__ == "__main__":
    main()
