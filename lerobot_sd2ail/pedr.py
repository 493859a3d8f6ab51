"""Prioritized expert demonstration replay (PEDR): proportional sum-tree buffers for real and pseudo experts."""

from __future__ import annotations

import torch
from torch import Tensor


class SumTree:
    """Complete binary tree of sums over `capacity` leaves (float64, on `device`); batched O(B log N) update and
    search with no host round trip."""

    def __init__(self, capacity: int, device: torch.device | str = "cpu"):
        self.size, self.depth = 2, 1
        while self.size < capacity:
            self.size, self.depth = 2 * self.size, self.depth + 1
        self.sums = torch.zeros(2 * self.size, dtype=torch.float64, device=device)

    @property
    def total(self) -> Tensor:
        return self.sums[1]

    def leaves(self, idx: Tensor) -> Tensor:
        return self.sums[idx + self.size]

    def update(self, idx: Tensor, values: Tensor) -> None:
        """Set leaves `idx` to `values` (the last of repeated indices wins) and refresh their ancestors."""
        idx, values = last_writes(idx.to(self.sums.device), values.detach().to(self.sums))
        nodes = idx + self.size
        self.sums[nodes] = values
        for _ in range(self.depth):  # parents recomputed from their children; repeated nodes get the same value
            nodes = nodes // 2
            self.sums[nodes] = self.sums[2 * nodes] + self.sums[2 * nodes + 1]

    def find(self, mass: Tensor) -> Tensor:
        """Leaf index i with prefix_sum(i) <= mass < prefix_sum(i + 1), for each entry of `mass`."""
        mass = mass.to(self.sums).clone()
        nodes = torch.ones(mass.shape[0], dtype=torch.long, device=mass.device)
        for _ in range(self.depth):
            left_sum = self.sums[2 * nodes]
            go_right = mass >= left_sum
            mass -= torch.where(go_right, left_sum, 0.0)
            nodes = 2 * nodes + go_right
        return nodes - self.size


def last_writes(idx: Tensor, values: Tensor) -> tuple[Tensor, Tensor]:
    """The distinct indices of `idx` with the value of each one's last occurrence (what sequential writes leave), so
    the scatter that follows has no duplicate indices and is deterministic on every device."""
    order, perm = torch.sort(idx, stable=True)
    last = torch.ones_like(order, dtype=torch.bool)
    last[:-1] = order[1:] != order[:-1]
    return order[last], values[perm[last]]


class PrioritizedBuffer:
    """FIFO buffer of fixed-dim samples with PEDR sampling.

    Priority p_i = min(|1 - D_i| + eps, 1); P(i) = p_i^zeta / sum_k p_k^zeta; w_i = (N P(i))^-eta /
    max_{j in batch} w_j (the reference's normalisation).
    New samples get the current max priority. `prioritized=False` gives uniform sampling and unit weights.
    `info_dim` float64 columns ride along with each sample unsampled (the pseudo buffer: confidence, generation step).
    """

    def __init__(
        self,
        capacity: int,
        dim: int,
        zeta: float,
        priority_eps: float,
        prioritized: bool = True,
        info_dim: int = 0,
        device: torch.device | str = "cpu",
    ):
        self.capacity = capacity
        self.data = torch.zeros(capacity, dim, device=device)
        self.info = torch.zeros(capacity, info_dim, dtype=torch.float64, device=device)
        self.zeta = zeta
        self.priority_eps = priority_eps
        self.prioritized = prioritized
        self.tree = SumTree(capacity, device)
        self.max_priority = torch.ones((), dtype=torch.float64, device=device)  # a tensor: no host sync to update
        self.count = 0  # filled slots
        self.pos = 0  # next FIFO slot

    def __len__(self) -> int:
        return self.count

    def add(self, x: Tensor, info: Tensor | None = None) -> None:
        """Append rows of `x` (and their `info` rows), overwriting the oldest when full."""
        x = x[-self.capacity :]
        n = x.shape[0]
        if n == 0:
            return
        idx = (self.pos + torch.arange(n, device=self.data.device)) % self.capacity
        self.data[idx] = x.detach().to(self.data)
        if info is not None:
            self.info[idx] = info[-self.capacity :].detach().to(self.info)
        self.tree.update(idx, self.max_priority.pow(self.zeta).expand(n))
        self.pos = int((self.pos + n) % self.capacity)
        self.count = min(self.count + n, self.capacity)

    def probabilities(self, idx: Tensor) -> Tensor:
        """P(i) = p_i^zeta / sum_k p_k^zeta."""
        return self.tree.leaves(idx) / self.tree.total

    def sample(self, batch_size: int, eta: float) -> tuple[Tensor, Tensor, Tensor]:
        """(indices, samples, importance weights) by stratified proportional sampling."""
        if self.count == 0:
            raise RuntimeError("cannot sample from an empty buffer")
        device = self.data.device
        if not self.prioritized:
            idx = torch.randint(0, self.count, (batch_size,), device=device)
            return idx, self.data[idx], torch.ones(batch_size, device=device)
        total = self.tree.total
        strata = torch.arange(batch_size, dtype=torch.float64, device=device)
        mass = strata + torch.rand(batch_size, dtype=torch.float64, device=device)
        idx = self.tree.find(mass * (total / batch_size)).clamp_(max=self.count - 1)
        return idx, self.data[idx], self.importance_weights(idx, eta)

    def importance_weights(self, idx: Tensor, eta: float) -> Tensor:
        """w_i = (N P(i))^-eta / max_j w_j, normalised by the largest weight among `idx` (the batch), as the
        reference does (not by the buffer-wide (N P_min)^-eta, which gives a smaller mean weight)."""
        w = (self.count * self.probabilities(idx)).pow(-eta)
        return (w / w.max()).float()

    def update_priorities(self, idx: Tensor, confidence: Tensor) -> None:
        """p_i = min(|1 - D_i| + eps, 1), stored as p_i^zeta."""
        if not self.prioritized:
            return
        p = ((1.0 - confidence.detach().double()).abs() + self.priority_eps).clamp(max=1.0)
        self.max_priority = torch.maximum(self.max_priority, p.max())
        self.tree.update(idx, p.pow(self.zeta))

    def state_dict(self, prefix: str) -> tuple[dict[str, Tensor], dict[str, float | int]]:
        """Tensors (data and priority leaves of the filled part) and scalars needed to resume exactly."""
        tensors = {
            f"{prefix}.data": self.data[: self.count].cpu(),
            f"{prefix}.priority": self.tree.sums[self.tree.size : self.tree.size + self.count].cpu(),
        }
        if self.info.shape[1]:
            tensors[f"{prefix}.info"] = self.info[: self.count].cpu()
        scalars = {f"{prefix}.count": self.count, f"{prefix}.pos": self.pos}
        scalars[f"{prefix}.max_priority"] = float(self.max_priority)
        return tensors, scalars

    def load_state_dict(self, prefix: str, tensors: dict[str, Tensor], scalars: dict) -> None:
        count, pos, data = int(scalars[f"{prefix}.count"]), int(scalars[f"{prefix}.pos"]), tensors[f"{prefix}.data"]
        if count > self.capacity or tuple(data.shape) != (count, self.data.shape[1]) or not 0 <= pos < self.capacity:
            raise ValueError(f"saved buffer '{prefix}' holds {tuple(data.shape)} (count {count}, position {pos}) but "
                             f"this run's holds at most ({self.capacity}, {self.data.shape[1]})")
        if count < self.capacity and pos != count:  # a full ring of a smaller capacity: its next write would skip rows
            raise ValueError(f"saved buffer '{prefix}' is a full ring of {count} rows; resume with the capacity it "
                             f"was written with ({count}), not {self.capacity}")
        self.data[:count] = data
        if f"{prefix}.info" in tensors:
            self.info[:count] = tensors[f"{prefix}.info"]
        self.tree = SumTree(self.capacity, self.data.device)
        if count:
            self.tree.update(torch.arange(count), tensors[f"{prefix}.priority"])
        self.count, self.pos = count, pos
        self.max_priority.fill_(float(scalars[f"{prefix}.max_priority"]))


class ExpertReplay:
    """One PEDR buffer per real expert trajectory; a batch of k takes k // n_traj samples from each, and one more
    from each of k mod n_traj trajectories drawn afresh per batch (every trajectory is sampled, even for k < n_traj)."""

    def __init__(self, trajectories: list[Tensor], zeta: float, priority_eps: float, prioritized: bool):
        """One buffer per trajectory, on the device its rows are on."""
        if not trajectories:
            raise ValueError("no real expert trajectories selected")
        self.buffers = []
        for x in trajectories:
            buf = PrioritizedBuffer(x.shape[0], x.shape[1], zeta, priority_eps, prioritized, device=x.device)
            buf.add(x)
            self.buffers.append(buf)

    def sample(self, batch_size: int, eta: float) -> tuple[list[Tensor], Tensor, Tensor]:
        """(per-buffer indices, samples, weights) with the batch split as evenly as possible over trajectories."""
        n, device = len(self.buffers), self.buffers[0].data.device
        sizes = [batch_size // n] * n
        if batch_size % n:  # no draw where n divides the batch; on the CPU stream: no wait on the device
            for i in torch.randperm(n)[: batch_size % n].tolist():
                sizes[i] += 1
        parts = [buf.sample(size, eta) if size else None for buf, size in zip(self.buffers, sizes, strict=True)]
        idx = [p[0] if p else torch.zeros(0, dtype=torch.long, device=device) for p in parts]
        x = torch.cat([p[1] for p in parts if p])
        w = torch.cat([p[2] for p in parts if p])
        return idx, x, w

    def update_priorities(self, idx: list[Tensor], confidence: Tensor) -> None:
        start = 0
        for buf, i in zip(self.buffers, idx, strict=True):
            if i.numel():
                buf.update_priorities(i, confidence[start : start + i.numel()])
            start += i.numel()

    def state_dict(self) -> tuple[dict[str, Tensor], dict]:
        tensors, scalars = {}, {}
        for k, buf in enumerate(self.buffers):
            t, s = buf.state_dict(f"expert{k}")
            tensors.update(t)
            scalars.update(s)
        return tensors, scalars

    def load_state_dict(self, tensors: dict[str, Tensor], scalars: dict) -> None:
        if f"expert{len(self.buffers) - 1}.count" not in scalars or f"expert{len(self.buffers)}.count" in scalars:
            raise ValueError("the saved expert buffers do not match the selected expert trajectories")
        for k, buf in enumerate(self.buffers):
            saved, selected = tensors[f"expert{k}.data"], buf.data[: buf.count]
            if saved.shape != selected.shape or not torch.allclose(saved.to(selected), selected, atol=1e-5):
                raise ValueError(f"the saved expert buffer 'expert{k}' holds {saved.shape[0]} frames that are not the "
                                 f"{selected.shape[0]} of the selected expert trajectory {k}: resume with the "
                                 "checkpoint's --dataset.episodes / --policy.expert_episodes")
            buf.load_state_dict(f"expert{k}", tensors, scalars)
