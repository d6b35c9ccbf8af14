"""The native library: C++ sources (the spiking DQN kernels, the CartPole step), how it is built,
cached and verified (`build`), and the declarations every call into it is checked against
(`boundary`). Its Python callers are `snnsweep.agents.native_update` and `snnsweep.agents.native_step`."""
