"""The global batch norm: two gloo processes on halves of a batch compute what one process
computes on the whole batch, in outputs, gradients and running statistics."""

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from zoo.models.batch_norm import GlobalBatchNorm2d


def _batch() -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(12, 3, 5, 4, generator=generator) * 2 + 1
    return x, torch.randn(12, 3, 5, 4, generator=generator)


def _step(norm: GlobalBatchNorm2d, x: torch.Tensor, weight: torch.Tensor) -> dict:
    x = x.clone().requires_grad_(True)
    (norm(x) * weight).sum().backward()
    return {
        "input_grad": x.grad,
        "weight_grad": norm.weight.grad.clone(),
        "bias_grad": norm.bias.grad.clone(),
        "running_mean": norm.running_mean.clone(),
        "running_var": norm.running_var.clone(),
    }


def _rank(rank: int, init: str, results: dict) -> None:
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    x, weight = _batch()
    share = slice(rank * 6, rank * 6 + 6)
    norm = GlobalBatchNorm2d(3)
    output = norm(x[share].clone())
    step = _step(GlobalBatchNorm2d(3), x[share], weight[share])
    for key in ("weight_grad", "bias_grad"):
        dist.all_reduce(step[key])
    results[rank] = {**step, "output": output.detach()}
    dist.destroy_process_group()


def test_two_processes_on_halves_match_one_on_the_whole(tmp_path):
    x, weight = _batch()
    whole = GlobalBatchNorm2d(3)
    expected = {**_step(whole, x, weight), "output": GlobalBatchNorm2d(3)(x).detach()}
    with mp.Manager() as manager:
        results = manager.dict()
        mp.spawn(_rank, args=(f"file://{tmp_path / 'init'}", results), nprocs=2)
        ranks = [dict(results[0]), dict(results[1])]
    for key in ("output", "input_grad"):
        joined = torch.cat([ranks[0][key], ranks[1][key]])
        torch.testing.assert_close(joined, expected[key], atol=1e-5, rtol=1e-5)
    for key in ("weight_grad", "bias_grad", "running_mean", "running_var"):
        for rank in ranks:
            torch.testing.assert_close(rank[key], expected[key], atol=1e-5, rtol=1e-5)
    # A plain batch norm of one half differs: the test can tell the two apart.
    half = torch.nn.BatchNorm2d(3)(x[:6]).detach()
    assert not torch.allclose(half, expected["output"][:6], atol=1e-3)
