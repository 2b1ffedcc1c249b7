"""VQA models, each a composition of named parts: image encoder (frozen, features cached),
question encoder, fusion, answer head.

- `PaperVQA` (PAPER.md s.3): pooled image features -> 1024-d (linear, tanh, L2 norm);
  word embedding + 2-layer LSTM (512) -> 1024-d question vector; element-wise product;
  two hidden layers of 1000 tanh units with dropout 0.5; softmax over the answer list.
- `StrongVQA`: keeps where things are in the frame. The feature grid is reduced by a 1x1
  convolution and flattened, so "the road bends to the left" is a statement about the left
  half of the grid; question-guided attention over the grid adds what the question asks
  about; the difference to the previous frame adds the motion (the car's yaw rate); the
  question comes from the MiniLM sentence encoder, so unseen phrasings land near known ones.
  With an encoder named `...+s16` the attention (and the grounding pointer with it) runs
  over the stride-16 cells: each fine cell's own features plus its stride-32 cell's.

`use_image` / `use_question` switch an input off (a learned constant takes its place), which
gives the question-only and image-only baselines trained exactly the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from whydrive.vqa.encoders import LITE_CHANNELS, LSTMQuestionEncoder, is_fine, unpack_fine


@dataclass(frozen=True)
class ModelConfig:
    kind: str = "paper"
    """paper or strong."""
    image_encoder: str = "efficientnet-lite2"
    input_hw: tuple[int, int] = (192, 256)
    """Frames are resized to this (height, width) before the image encoder."""
    crop_top: float = 0.0
    """Share of the frame's height cut off the top first. Above the horizon (the middle row
    of a level camera) there is no road; cutting it gives the road more grid cells."""
    vgg_weights: str | None = None
    use_image: bool = True
    use_question: bool = True
    use_prev_frame: bool = True
    """strong only: also look at the dataset's previous frame (`BuildConfig.prev_offset_s`
    earlier; the checkpoint keeps the offset, so live use matches)."""
    mirror_augment: bool = True
    """strong only: train on mirrored frames too, with left and right swapped."""
    grounding: bool = False
    """strong only: also say where in the frame the object the answer is about is: the
    first attention glimpse is trained to point at it (the dataset's `Box`), a box head
    regresses its box from each grid cell, and an objectness head says whether the answer
    is about an object at all (`vqa.grounding`)."""
    count_cells: bool = False
    """strong only: a counting pathway beside the attention. Softmax attention averages
    the cells it looks at, so one car and three cars read alike; each cell instead gets a
    question-conditioned sigmoid score and the scores are summed over the grid, an
    unnormalised count the head can read (the sigmoid-attention counting baseline of Zhang,
    Hare and Prugel-Bennett, ICLR 2018). Off by default: on the scene dataset it scored
    count 0.412 against 0.453 without (README, the scene explainer's misses); the layout
    pathway already sums over the grid."""
    object_density: bool = False
    """strong only: a density head (`vqa.density`) maps each cell's question-independent
    features to the expected number of cars and of pedestrians there, trained against the
    dataset's objects (`objects.json`); the maps' sums are read by the answer head beside
    the attention. Unlike `count_cells` the cells are told what to count."""
    density_kernel: int = 1
    """object_density: 1, the head reads each cell alone (two 1x1 layers); 3, two 3x3
    convolutions over the cell grid first, so that a cell sees its neighbours (how far a
    car it is part of extends, and so what share of its unit mass is this cell's)."""

    @property
    def reads_prev_frame(self) -> bool:
        return self.kind == "strong" and self.use_prev_frame

    @property
    def fine_cells(self) -> bool:
        """strong only: the encoder packs a stride-16 grid beside its stride-32 one
        (`efficientnet-lite0+s16`); attention, pointer and box head then work on the finer
        cells."""
        return self.kind == "strong" and is_fine(self.image_encoder)

    def pointer_hw(self, grid_hw: tuple[int, int]) -> tuple[int, int]:
        """The cells the attention and the pointer run over, for an encoder grid of
        `grid_hw`."""
        h, w = grid_hw
        return (2 * h, 2 * w) if self.fine_cells else (h, w)
    embed_dim: int = 300
    hidden: int = 1024
    head_hidden: int = 1000
    dropout: float = 0.5


class PaperVQA(nn.Module):
    def __init__(self, cfg: ModelConfig, image_channels: int, vocab_size: int,
                 n_answers: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.image_proj = nn.Linear(image_channels, cfg.hidden)
        self.question = LSTMQuestionEncoder(vocab_size, cfg.embed_dim, cfg.hidden // 2, 2)
        self.question_proj = nn.Linear(self.question.out_dim, cfg.hidden)
        self.null_image = nn.Parameter(torch.zeros(cfg.hidden))
        self.null_question = nn.Parameter(torch.zeros(cfg.hidden))
        self.head = nn.Sequential(
            nn.Linear(cfg.hidden, cfg.head_hidden), nn.Tanh(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.head_hidden, cfg.head_hidden), nn.Tanh(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.head_hidden, n_answers))

    def forward(self, batch: dict) -> torch.Tensor:
        b = batch["tokens"].shape[0]
        if self.cfg.use_image:
            v = F.normalize(torch.tanh(self.image_proj(batch["pooled"])), dim=1)
        else:
            v = torch.tanh(self.null_image).expand(b, -1)
        if self.cfg.use_question:
            # Templates repeat: run the LSTM once per distinct question in the batch.
            uniq, inverse = torch.unique(batch["tokens"], dim=0, return_inverse=True)
            lengths = (uniq != 0).sum(dim=1)
            q = torch.tanh(self.question_proj(self.question(uniq, lengths)))[inverse]
        else:
            q = torch.tanh(self.null_question).expand(b, -1)
        return self.head(v * q)


class GridReducer(nn.Module):
    """1x1 conv to a few channels, flattened in grid order: a layout vector."""

    def __init__(self, channels: int, reduced: int, cells: int, out: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, reduced, 1)
        self.fc = nn.Linear(reduced * cells, out)

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        return F.relu(self.fc(torch.flatten(F.relu(self.conv(grid)), 1)))


class QuestionAttention(nn.Module):
    """Question-guided soft attention over grid cells (with position embeddings). With
    `fine_channels` the grid is packed (`encoders.pack_fine`) and the cells are the
    stride-16 ones: each gets its own features plus its stride-32 cell's."""

    def __init__(self, channels: int, q_dim: int, cells: int, dim: int = 256,
                 glimpses: int = 2, fine_channels: int = 0) -> None:
        super().__init__()
        self.fine_channels = fine_channels
        if fine_channels:
            self.v_fine = nn.Conv2d(fine_channels, dim, 1)
            channels = LITE_CHANNELS
        self.v = nn.Conv2d(channels, dim, 1)
        self.pos = nn.Parameter(torch.zeros(1, dim, cells))
        self.q = nn.Linear(q_dim, dim)
        self.score = nn.Conv1d(dim, glimpses, 1)
        self.out_dim = dim * glimpses

    def forward(self, grid: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        return self.attend(self.cells(grid), q)[0]

    def cells(self, grid: torch.Tensor) -> torch.Tensor:
        """The cells' features (B, D, P), which do not depend on the question."""
        if not self.fine_channels:
            return torch.flatten(self.v(grid), 2) + self.pos
        coarse, fine = unpack_fine(grid)
        v = self.v(coarse)
        v = v.repeat_interleave(2, dim=2).repeat_interleave(2, dim=3) + self.v_fine(fine)
        return torch.flatten(v, 2) + self.pos

    def attend(self, v: torch.Tensor, q: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(attended features, the glimpses' scores (B, G, P) before the softmax, the
        question-conditioned cell features (B, D, P))."""
        h = torch.tanh(v + self.q(q).unsqueeze(2))
        s = self.score(h)  # (B, G, P)
        a = torch.softmax(s, dim=2)
        return torch.flatten(torch.einsum("bgp,bdp->bgd", a, v), 1), s, h


COUNT_MAPS = 2
"""Count maps of the counting pathway: two, so that one can follow what the question asks
to count while the other is free for what tells it apart (a car ahead against one parked)."""


class StrongVQA(nn.Module):
    def __init__(self, cfg: ModelConfig, image_channels: int, grid_hw: tuple[int, int],
                 q_dim: int, n_answers: int, dim: int = 512) -> None:
        super().__init__()
        self.cfg = cfg
        cells = grid_hw[0] * grid_hw[1]
        self.q_proj = nn.Sequential(nn.Linear(q_dim, dim), nn.ReLU())
        self.layout = GridReducer(image_channels, 32, cells, dim)
        fine = (image_channels - LITE_CHANNELS) // 4 if cfg.fine_cells else 0
        if cfg.fine_cells and (fine <= 0 or (image_channels - LITE_CHANNELS) % 4):
            raise ValueError(f"image encoder {cfg.image_encoder} packs a stride-16 grid, but "
                             f"the grid has {image_channels} channels; expected "
                             f"{LITE_CHANNELS} plus 4 per fine channel")
        self.attention = QuestionAttention(image_channels, dim, 4 * cells if fine else cells,
                                           fine_channels=fine)
        v_dim = dim + self.attention.out_dim
        if cfg.use_prev_frame:
            self.motion = GridReducer(image_channels, 16, cells, dim // 2)
            v_dim += dim // 2
        if cfg.count_cells:
            self.counter = nn.Conv1d(self.attention.v.out_channels, COUNT_MAPS, 1)
            # Start near zero cells counted: a sum over hundreds of cells at sigmoid(0)
            # would swamp the head on the first steps.
            nn.init.constant_(self.counter.bias, -6.0)
            self.count_proj = nn.Sequential(nn.Linear(2 * COUNT_MAPS, dim // 4), nn.ReLU())
            v_dim += dim // 4
        if cfg.object_density:
            from whydrive.vqa.density import DENSITY_KINDS, DensityHead

            self.density = DensityHead(self.attention.v.out_channels, cfg.density_kernel,
                                       cfg.pointer_hw(grid_hw))
            self.density_proj = nn.Sequential(nn.Linear(2 * len(DENSITY_KINDS), dim // 4),
                                              nn.ReLU())
            v_dim += dim // 4
        self.v_proj = nn.Sequential(nn.Linear(v_dim, dim), nn.ReLU())
        if cfg.grounding:
            # Each cell predicts the object's box relative to itself (FCOS-style), so any
            # cell the pointer lands on inside a large object still gives its box.
            self.box = nn.Conv1d(self.attention.v.out_channels, 4, 1)
            self.objectness = nn.Linear(2 * dim, 1)
        self.null_image = nn.Parameter(torch.zeros(dim))
        self.null_question = nn.Parameter(torch.zeros(q_dim))
        self.head = nn.Sequential(nn.Dropout(0.3), nn.Linear(2 * dim, dim), nn.ReLU(),
                                  nn.Dropout(0.3), nn.Linear(dim, n_answers))

    def forward(self, batch: dict) -> torch.Tensor:
        return self.outputs(batch)["logits"]

    def density_map(self, cells: torch.Tensor) -> torch.Tensor:
        """`object_density`: the expected number of each `vqa.density.DENSITY_KINDS` kind in
        each cell (frames, kinds, P), from the cells' features (`attention.cells(grid)`)."""
        return self.density(cells)

    def outputs(self, batch: dict) -> dict[str, torch.Tensor]:
        """`logits` (B, answers); with grounding and the image also `ground` (B, P): the
        pointer's scores over grid cells (the first glimpse's, before its softmax), `box`
        (B, P, 4): each cell's box of the object (dx, dy of its centre from the cell's
        centre, log width, log height; grid cells), `objectness` (B,): the logit that the
        answer is about an object in the frame. With the image also `attention` (B, G, P):
        each glimpse's weights over the grid cells, where the answer looked; with `count_cells`
        also `count_map` (B, COUNT_MAPS, P), each cell's share of the count; with
        `object_density` also `density` (frames, kinds, P): the expected number of each
        `vqa.density.DENSITY_KINDS` kind in each cell, one row per grid of the batch (per
        distinct frame where `image_index` is given)."""
        qv = batch["qvec"] if self.cfg.use_question else \
            self.null_question.expand(batch["qvec"].shape[0], -1)
        q = self.q_proj(qv)
        out: dict[str, torch.Tensor] = {}
        if self.cfg.use_image:
            grid = batch["grid"]
            # Several questions about one frame: the frame's own features once. With
            # `image_index` the grids are one per distinct frame, indexed per question.
            idx = batch.get("image_index")
            cells, layout = self.attention.cells(grid), self.layout(grid)
            motion = self.motion(grid - batch["prev_grid"]) if self.cfg.use_prev_frame \
                else None
            counted = None
            if self.cfg.object_density:
                # Per frame (before the questions' index): the map is the frame's, whatever
                # is asked.
                out["density"] = self.density_map(cells)
                n = out["density"].sum(dim=2)
                counted = self.density_proj(torch.cat([n, torch.log1p(n)], dim=1))
            if idx is not None:
                cells, layout = cells[idx], layout[idx]
                motion = motion[idx] if motion is not None else None
                counted = counted[idx] if counted is not None else None
            attended, scores, h = self.attention.attend(cells, q)
            out["attention"] = torch.softmax(scores, dim=2)
            parts = [layout, attended] + ([motion] if motion is not None else [])
            if self.cfg.count_cells:
                c = torch.sigmoid(self.counter(h))  # (B, COUNT_MAPS, P)
                n = c.sum(dim=2)
                parts.append(self.count_proj(torch.cat([n, torch.log1p(n)], dim=1)))
                out["count_map"] = c
            if counted is not None:
                parts.append(counted)
            v = self.v_proj(torch.cat(parts, dim=1))
            if self.cfg.grounding:
                out["ground"] = scores[:, 0]
                out["box"] = self.box(h).transpose(1, 2)
        else:
            v = self.null_image.expand(q.shape[0], -1)
        fused = torch.cat([v * q, v], dim=1)
        out["logits"] = self.head(fused)
        if "ground" in out:
            out["objectness"] = self.objectness(fused).squeeze(1)
        return out
