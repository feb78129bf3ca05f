"""navllm.models.onednn_linear: oneDNN's linear agrees with F.linear, forward and backward."""
import copy

import pytest
import torch
from torch import nn

from navllm.models import onednn_linear
from navllm.models.onednn_linear import MIN_ROWS, RoutedLinear, route_linears

pytestmark = pytest.mark.skipif(not onednn_linear.available(), reason="this PyTorch build has no oneDNN")


def twins(d_in=128, d_out=256):
    plain = nn.Linear(d_in, d_out)
    routed = nn.Linear(d_in, d_out)
    routed.load_state_dict(plain.state_dict())
    return plain, route_linears(routed)


@pytest.mark.parametrize("shape", [(MIN_ROWS, 128), (6, 281, 128), (700, 128)])
def test_a_routed_layer_computes_what_f_linear_does_forward_and_backward(shape):
    torch.manual_seed(0)
    plain, routed = twins()
    x = torch.randn(*shape, requires_grad=True)
    x2 = x.detach().clone().requires_grad_()
    y, y2 = plain(x), routed(x2)
    grad = torch.randn_like(y)
    y.backward(grad)
    y2.backward(grad)
    torch.testing.assert_close(y2, y, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(x2.grad, x.grad, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(routed.weight.grad, plain.weight.grad, rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(routed.bias.grad, plain.bias.grad, rtol=1e-5, atol=1e-4)
    with torch.no_grad():  # evaluation's path, without an autograd node: the same product
        assert torch.equal(routed(x2), y2)


def test_a_few_rows_a_narrow_input_or_autocast_take_f_linear_bit_for_bit():
    torch.manual_seed(0)
    for d_in, rows in ((128, MIN_ROWS - 1), (2, 500)):
        plain, routed = twins(d_in)
        x = torch.randn(rows, d_in)
        assert torch.equal(routed(x), plain(x))
    plain, routed = twins()
    x = torch.randn(500, 128)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(routed(x), plain(x))


def test_routing_keeps_the_parameters_and_survives_a_copy():
    model = nn.Sequential(nn.Linear(128, 128), nn.ReLU(), nn.Linear(128, 6))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    route_linears(model)
    assert [type(m) for m in model if isinstance(m, nn.Linear)] == [RoutedLinear, RoutedLinear]
    assert model.state_dict().keys() == before.keys()
    assert all(torch.equal(model.state_dict()[k], v) for k, v in before.items())
    twin = copy.deepcopy(model)
    x = torch.randn(200, 128)
    assert torch.equal(twin(x), model(x))
    assert type(route_linears(twin)[0]) is RoutedLinear  # routing twice changes nothing


def test_a_linear_subclass_keeps_its_own_forward():
    class Doubled(nn.Linear):
        def forward(self, x):
            return 2 * super().forward(x)

    layer = route_linears(nn.Sequential(Doubled(128, 128)))[0]
    assert type(layer) is Doubled


def test_bench_linear_prints_both_rates_per_shape(capsys):
    import json

    from navllm.bench.linear import SHAPES, main

    assert main(["--seconds", "0.02"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [(s["rows"], s["in"], s["out"]) for s in out["shapes"]] == list(SHAPES)
    assert all(s["mkl_gflops"] > 0 and s["onednn_gflops"] > 0 and s["max_abs_diff"] < 1e-3 for s in out["shapes"])
