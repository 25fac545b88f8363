"""Dense peak TFLOP/s of common GPUs (vendor data sheets, no sparsity), for utilisation on CUDA.

    >>> peak_tflops("NVIDIA H100 80GB HBM3", "bfloat16")
    989.0
    >>> peak_tflops("Intel Xeon", "float32") is None
    True
"""

from __future__ import annotations

# (substring of torch.cuda.get_device_name, {dtype: dense TFLOP/s}); first match wins, so the
# more specific names come first. float32 is the non-tensor-core FP32 rate.
PEAK_TFLOPS: list[tuple[str, dict[str, float]]] = [
    ("H200", {"bfloat16": 989.0, "float16": 989.0, "float32": 67.0}),
    ("H100 PCIe", {"bfloat16": 756.0, "float16": 756.0, "float32": 51.0}),
    ("H100", {"bfloat16": 989.0, "float16": 989.0, "float32": 67.0}),  # SXM / HBM3
    ("A100", {"bfloat16": 312.0, "float16": 312.0, "float32": 19.5}),
    ("L4", {"bfloat16": 121.0, "float16": 121.0, "float32": 30.3}),
    ("RTX 4090", {"bfloat16": 165.2, "float16": 165.2, "float32": 82.6}),
]


def peak_tflops(device_name: str | None, dtype: str) -> float | None:
    if not device_name:
        return None
    for key, table in PEAK_TFLOPS:
        if key.lower() in device_name.lower():
            return table.get(dtype)
    return None


def utilisation(flops: float, latency_ms: float | None, device_name: str | None, dtype: str) -> float | None:
    """Achieved / peak FLOP rate (0..1), or None when the GPU or the latency is unknown."""
    peak = peak_tflops(device_name, dtype)
    if peak is None or not latency_ms:
        return None
    return flops / (latency_ms * 1e-3) / (peak * 1e12)
