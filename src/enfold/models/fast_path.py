"""The control path (encoder U + action head D) prepared for deployment: one precision, optionally `torch.compile`d,
and on a GPU optionally the fixed-shape Euler loop captured as one CUDA graph.

None of the options changes what is computed: given the same noise, `FastControlPath` returns the chunk of
`Enfold.act` (exactly in fp32 without compilation; to float tolerance when compiled or in bf16). `cached=False`
recomputes the whole action-head sequence at every Euler step (`ActionHead.sample_uncached`): the latency baseline.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch

from .enfold import Enfold
from .flow import euler_sample

PRECISIONS: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16}


def precision_dtype(name: str) -> torch.dtype:
    """'fp32' or 'bf16' -> the torch dtype (the two precisions the control path supports on CPU and GPU)."""
    try:
        return PRECISIONS[name]
    except KeyError:
        raise ValueError(f"unknown precision {name!r}; choose one of {sorted(PRECISIONS)}") from None


class _GraphedCall:
    """A fixed-shape CUDA function replayed from one captured CUDA graph: inputs are copied into static buffers."""

    def __init__(self, fn: Callable[..., torch.Tensor], example: tuple[torch.Tensor, ...], warmup: int = 3) -> None:
        with torch.inference_mode(False):  # plain tensors: copy_ into them works inside and outside inference mode
            self.inputs = tuple(x.clone() for x in example)
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):  # warm-up off the capture stream (allocator, cuBLAS workspaces)
            for _ in range(warmup):
                fn(*self.inputs)
        torch.cuda.current_stream().wait_stream(stream)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.output = fn(*self.inputs)

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        for static, value in zip(self.inputs, inputs, strict=True):
            static.copy_(value)
        self.graph.replay()
        return self.output.clone()  # the static output is overwritten by the next replay


class FastControlPath:
    """Encoder + action head of `model` in `dtype`, with the chosen execution options.

    The model's encoder and action head are cast to `dtype` in place. `compile` wraps the encoder pass and the whole
    chunk (context + Euler loop) in `torch.compile` (inductor by default); `cuda_graph` (CUDA only, not with
    `compile`: use compile_mode="reduce-overhead" for both) captures the chunk once per input shape and replays it.
    """

    def __init__(
        self,
        model: Enfold,
        dtype: str | torch.dtype = "fp32",
        compile: bool = False,
        compile_mode: str | None = None,
        compile_backend: str = "inductor",
        cuda_graph: bool = False,
        cached: bool = True,
        num_steps: int | None = None,
    ) -> None:
        self.model = model.eval()
        self.dtype = precision_dtype(dtype) if isinstance(dtype, str) else dtype
        if self.dtype not in PRECISIONS.values():
            raise ValueError(f"dtype {self.dtype} is not one of the supported precisions {sorted(PRECISIONS)}")
        self.device = model.device
        if cuda_graph and self.device.type != "cuda":
            raise ValueError(f"cuda_graph needs the model on a CUDA device; it is on {self.device}")
        if cuda_graph and compile:
            raise ValueError("cuda_graph and compile together: use compile=True, compile_mode='reduce-overhead'")
        model.encoder.to(self.dtype)
        model.action_head.to(self.dtype)
        self.cached = cached
        self.cuda_graph = cuda_graph
        self.num_steps = num_steps or model.config.action_head.sampling_steps
        self.sigmas = model.action_head.schedule.inference_sigmas(self.num_steps, self.device)
        self._encode: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] = self._encode_eager
        self._chunk: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor] = self._chunk_eager
        if compile:
            # fullgraph: both functions trace to one graph each (no breaks), what reduce-overhead's CUDA graphs need
            options = {"mode": compile_mode, "backend": compile_backend, "dynamic": False, "fullgraph": True}
            self._encode = torch.compile(self._encode_eager, **options)
            self._chunk = torch.compile(self._chunk_eager, **options)
        self._graphs: dict[tuple[tuple[int, ...], ...], _GraphedCall] = {}

    def _encode_eager(self, canvas: torch.Tensor, text_pooled: torch.Tensor) -> torch.Tensor:
        return self.model.encoder(canvas, text_pooled).z

    def _chunk_eager(self, z: torch.Tensor, state: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        head = self.model.action_head
        if self.cached:  # what ActionHead.sample computes, with the sigmas prepared once
            context = head.context(z, state)
            return euler_sample(lambda x, s: head.velocity(x, s, context).float(), noise.float(), self.sigmas)
        return euler_sample(lambda x, s: head.velocity_uncached(x, s, z, state).float(), noise.float(), self.sigmas)

    @torch.no_grad()
    def encode(self, canvas: torch.Tensor, text_pooled: torch.Tensor) -> torch.Tensor:
        """canvas (B, 3, H, W) in [0, 1], pooled instruction features (B, P) -> z (B, N, z_dim) in `dtype`."""
        return self._encode(canvas.to(self.device), text_pooled.to(self.device, self.dtype))

    @torch.no_grad()
    def chunk(self, z: torch.Tensor, state: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """z, normalized state (B, S) and the initial noise (B, horizon, A) -> the action chunk, float32."""
        z, state, noise = z.to(self.device, self.dtype), state.to(self.device), noise.to(self.device)
        if not self.cuda_graph:
            return self._chunk(z, state, noise)
        key = (tuple(z.shape), tuple(state.shape), tuple(noise.shape))
        if key not in self._graphs:
            self._graphs[key] = _GraphedCall(self._chunk_eager, (z, state, noise))
        return self._graphs[key](z, state, noise)

    def noise(self, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """The initial noise of `ActionHead.sample` (drawn on the CPU, so a seed gives the same chunk everywhere)."""
        return self.model.action_head.initial_noise(batch_size, generator).to(self.device)

    @torch.no_grad()
    def __call__(
        self,
        canvas: torch.Tensor,
        text_pooled: torch.Tensor,
        state: torch.Tensor,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        noise = self.noise(canvas.shape[0], generator) if noise is None else noise
        return self.chunk(self.encode(canvas, text_pooled), state, noise)

    def act(
        self,
        observation: Mapping[str, Any],
        instruction: str | list[str] | None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """`Enfold.act` on this path: the same observation checks and text encoder, then encoder + action head."""
        canvas, state, batch_size = self.model.prepare_observation(observation)
        if state is None:
            raise ValueError("observation['state'] is missing: the action head reads the proprioceptive state")
        text = self.model.encode_text(instruction, batch_size)
        return self(canvas, text.pooled, state, noise, generator)
