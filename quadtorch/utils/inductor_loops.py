"""A C++ wrapper for torch's ``while_loop_stack_output`` (inductor, torch 2.13).

The forward of a differentiated ``while_loop`` is ``while_loop_stack_output``: the loop that also
keeps every step's carry for the backward. Torch 2.13's inductor generates it in Python only
(``CppWrapperCpu.codegen_while_loop``: "NYI cpp wrapper for while_loop_stack_output"), and on a small
batch that Python wrapper's buffer allocations and kernel calls cost more than the kernels
(docs/benchmarks.md, "Levers measured in session 39"). :func:`stack_output_cpp_wrapper` generates it
in C++ while a graph compiles, as the Python wrapper does it: the same loop, each step's carries kept
in a list, stacked along a new first dimension after the loop (one step's carries when the loop runs
no step).
"""
from __future__ import annotations

import contextlib

# a marker of this code generator for the compile cache's key: change it when the generated code changes
VERSION = "1"


def _codegen_while_loop(self, while_loop, stack_output=False):
    """``CppWrapperCpu.codegen_while_loop`` with ``stack_output`` (the original's otherwise)."""
    import torch
    from torch._inductor import ir
    from torch._inductor.codegen.wrapper import EnterSubgraphLine, ExitSubgraphLine
    try:        # torch's own, where it has one (2.13 refuses the stacking loop at once, before writing a line)
        return _ORIGINAL[0](self, while_loop, stack_output)
    except NotImplementedError:
        if not stack_output:
            raise
    name = while_loop.get_name()
    carried = [buf.codegen_reference() for buf in while_loop.carried_inputs]
    additional = [buf.codegen_reference() for buf in while_loop.additional_inputs]
    if len(while_loop.outputs) != len(carried):     # the op's contract: one stacked output per carry
        raise RuntimeError(f"while_loop_stack_output: {len(while_loop.outputs)} outputs for {len(carried)} carries")
    bool_pred = isinstance(while_loop.cond_subgraph.graph.graph_outputs[0], ir.ShapeAsConstantBuffer)
    cond_result = f"{name}_cond_result"
    self.writeline(f"bool {cond_result};" if bool_pred else f"RAIIAtenTensorHandle {cond_result};")
    carries = [f"{name}_carry{i}" for i in range(len(carried))]
    stacks = [f"{name}_steps{i}" for i in range(len(carried))]
    for outer, carry, steps in zip(carried, carries, stacks):
        self.writeline(f"AtenTensorHandle {carry}_handle;")
        self.writeline(f"AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_assign_tensors_out({outer}, &{carry}_handle));")
        self.writeline(f"RAIIAtenTensorHandle {carry}({carry}_handle);")
        self.writeline(f"std::vector<RAIIAtenTensorHandle> {steps};")
    inputs = [*carries, *additional]

    self.writeline("while (1) {")
    self.writeline(EnterSubgraphLine(self, while_loop.cond_subgraph.graph))
    self.codegen_subgraph(while_loop.cond_subgraph, inputs, [cond_result])
    if bool_pred:
        flag = cond_result
    else:
        flag = f"{cond_result}_scalar"
        self.codegen_tensor_item(torch.bool, cond_result, flag)
    self.writeline(f"if (!{flag}) break;")
    self.writeline(ExitSubgraphLine(self))
    self.writeline(EnterSubgraphLine(self, while_loop.body_subgraph.graph))
    self.codegen_subgraph(while_loop.body_subgraph, inputs, list(carries))
    self.writeline(ExitSubgraphLine(self))
    # the body's outputs are new buffers each step (a while_loop's body may not return its inputs):
    # keeping a handle keeps the step's values
    for carry, steps in zip(carries, stacks):
        self.writeline(f"{{ AtenTensorHandle kept; AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_new_tensor_handle({carry}, &kept)); "
                       f"{steps}.emplace_back(kept); }}")
    self.writeline("}")

    stack = f"{name}_stack"
    self.writeline(f"auto {stack} = []{_STACK_LAMBDA.strip()};")
    for out, carry, steps in zip(while_loop.outputs, carries, stacks):
        self.writeline(f"RAIIAtenTensorHandle {out.get_name()} = {stack}({steps}, {carry});")


# the helper the generated code calls: the steps' tensors (each contiguous or not) copied into one
# contiguous tensor [steps, *shape], as torch.stack(steps, 0) makes it; no step: the carry's start
_STACK_LAMBDA = r"""
(std::vector<RAIIAtenTensorHandle>& steps, RAIIAtenTensorHandle& start) -> RAIIAtenTensorHandle {
    if (steps.empty()) {
        AtenTensorHandle kept;
        AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_new_tensor_handle(start, &kept));
        steps.emplace_back(kept);
    }
    AtenTensorHandle first = steps[0].get();
    int64_t dim;
    int32_t dtype, device_type, device_index;
    int64_t* sizes;
    AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_get_dim(first, &dim));
    AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_get_sizes(first, &sizes));
    AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_get_dtype(first, &dtype));
    AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_get_device_type(first, &device_type));
    AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_get_device_index(first, &device_index));
    std::vector<int64_t> size(dim + 1), stride(dim + 1);
    size[0] = static_cast<int64_t>(steps.size());
    for (int64_t d = 0; d < dim; ++d) size[d + 1] = sizes[d];
    int64_t numel = 1;
    for (int64_t d = dim; d >= 0; --d) { stride[d] = numel; numel *= size[d]; }
    AtenTensorHandle out_handle;
    AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_empty_strided(dim + 1, size.data(), stride.data(), dtype, device_type,
                                                         device_index, &out_handle));
    RAIIAtenTensorHandle out(out_handle);
    const size_t row_bytes = static_cast<size_t>(stride[0]) * aoti_torch_dtype_element_size(dtype);
    char* out_data;
    AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_get_data_ptr(out, reinterpret_cast<void**>(&out_data)));
    for (size_t k = 0; k < steps.size(); ++k) {
        bool contiguous;
        AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_is_contiguous(steps[k].get(), &contiguous));
        if (contiguous && device_type == aoti_torch_device_type_cpu()) {   // most carries: a plain copy
            void* data;
            AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_get_data_ptr(steps[k].get(), &data));
            std::memcpy(out_data + k * row_bytes, data, row_bytes);
            continue;
        }
        AtenTensorHandle row;
        AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch__reinterpret_tensor(out, dim, size.data() + 1, stride.data() + 1,
                                                                   static_cast<int64_t>(k) * stride[0], &row));
        RAIIAtenTensorHandle row_raii(row);
        AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_copy_(row, steps[k].get(), 0));
    }
    return out;
}
"""

_ORIGINAL: list = []


@contextlib.contextmanager
def stack_output_cpp_wrapper():
    """While a graph compiles: inductor's C++ wrapper generates ``while_loop_stack_output``."""
    from torch._inductor.codegen.cpp_wrapper_cpu import CppWrapperCpu
    if _ORIGINAL:   # already patched (a compile inside a compile)
        yield
        return
    _ORIGINAL[:] = [CppWrapperCpu.codegen_while_loop]
    CppWrapperCpu.codegen_while_loop = _codegen_while_loop
    try:
        yield
    finally:
        CppWrapperCpu.codegen_while_loop = _ORIGINAL[0]
        _ORIGINAL.clear()
