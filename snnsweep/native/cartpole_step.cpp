// One environment step of a DQN population on CartPole in native code: epsilon-greedy over the
// greedy actions, gymnasium's CartPole dynamics, the transition into each member's replay ring,
// the episode return, epsilon's decay and the spike totals.
//
// The same operations, in the same order and the same precision, as
// snnsweep.agents.dqn.DQNPopulation.step's Python (numpy) path, which stays the reference and
// the fallback: float64 state and epsilon, float32 observations and replay rows. Built with the
// spiking kernel into one library, but with no multiply-add contracted into an FMA (an FMA rounds
// once where numpy rounds twice; GCC contracts by default, in ISO C++ mode too), and cos / sin
// from the C library, as gymnasium's math.cos / math.sin. What needs a random stream stays in Python: the exploration
// draws are read from the blocks ExplorationStreams keeps, and a member whose episode ended is
// reset there (its initial state is drawn from the environment's generator).
#include <cmath>
#include <cstdint>

#if defined(__clang__)
#pragma clang fp contract(off)  // clang ignores GCC's optimize attribute below
#endif

extern "C" {

// For the M working members rows[r] (indices into the population's P members):
//   uv [P, block, 2] exploration draws, uv_pos [P] the next unread draw of each member (the caller
//   refills a member's block before it runs out); epsilon [P]; greedy [M] the network's actions,
//   `actions` how many there are; state [P, 4] float64 and elapsed [P] the CartPoles, physics [9]
//   their constants (gravity, masspole, total mass, length, polemass_length, force, tau, x and
//   theta thresholds, as snnsweep.envs.cartpole.PHYSICS gives them), `reward` what every step
//   earns; obs [P, 4] the observations acted on, overwritten with the next ones (a member whose
//   episode ended gets its reset state from the caller); episode_return [P]; replay
//   [P, capacity, columns] rows (obs, next obs, action, reward, done), position / size [P];
//   spikes [M, L] and spike_totals [P, L] (L = 0: none). The Python side (snnsweep.native.boundary)
//   checks every shape; the values are checked here, before anything is written.
// Out: action [M] and ended [M] (bit 0 terminated, bit 1 truncated). Returns how many ended, or -1
// where a row is outside the population or a member has no unread draw left.
__attribute__((optimize("fp-contract=off")))
int cartpole_dqn_step(int M, int P, const int64_t* rows, const double* uv, int64_t* uv_pos, int block,
                      double* epsilon, double eps_end, double eps_decay, const int64_t* greedy, int actions,
                      double* state, int64_t* elapsed, int max_steps, const double* physics, double reward,
                      float* obs, double* episode_return, float* replay, int64_t capacity, int columns,
                      int64_t* position, int64_t* size, int truncation_as_terminal, const float* spikes,
                      double* spike_totals, int layers, int64_t* action, uint8_t* ended) {
  for (int r = 0; r < M; ++r)
    if (rows[r] < 0 || rows[r] >= P || uv_pos[rows[r]] < 0 || uv_pos[rows[r]] >= block) return -1;
  const double gravity = physics[0], masspole = physics[1], total_mass = physics[2], length = physics[3],
               polemass_length = physics[4], force_mag = physics[5], tau = physics[6],
               x_threshold = physics[7], theta_threshold = physics[8];
  int count = 0;
  for (int r = 0; r < M; ++r) {
    const int64_t m = rows[r];
    for (int l = 0; l < layers; ++l) spike_totals[m * layers + l] += static_cast<double>(spikes[r * layers + l]);
    const double* draw = uv + (m * block + uv_pos[m]) * 2;
    ++uv_pos[m];
    // numpy: (v * actions).astype(int64) truncates; where(u > epsilon, greedy, explore)
    const int64_t explore = static_cast<int64_t>(draw[1] * static_cast<double>(actions));
    const int64_t a = draw[0] > epsilon[m] ? greedy[r] : explore;
    action[r] = a;

    double* s = state + m * 4;
    const double x = s[0], x_dot = s[1], theta = s[2], theta_dot = s[3];
    const double force = a == 1 ? force_mag : -force_mag;
    const double costheta = std::cos(theta), sintheta = std::sin(theta);
    const double temp = (force + polemass_length * (theta_dot * theta_dot) * sintheta) / total_mass;
    const double thetaacc = (gravity * sintheta - costheta * temp) /
                            (length * (4.0 / 3.0 - masspole * (costheta * costheta) / total_mass));
    const double xacc = temp - polemass_length * thetaacc * costheta / total_mass;
    s[0] = x + tau * x_dot;
    s[1] = x_dot + tau * xacc;
    s[2] = theta + tau * theta_dot;
    s[3] = theta_dot + tau * thetaacc;
    const int64_t steps = ++elapsed[m];
    const bool terminated = std::fabs(s[0]) > x_threshold || std::fabs(s[2]) > theta_threshold;
    const bool truncated = steps >= max_steps;
    ended[r] = static_cast<uint8_t>(terminated | (truncated << 1));
    count += terminated || truncated;

    float* row = replay + (m * capacity + position[m]) * columns;
    float* o = obs + m * 4;
    for (int k = 0; k < 4; ++k) {
      row[k] = o[k];
      o[k] = row[4 + k] = static_cast<float>(s[k]);
    }
    row[8] = static_cast<float>(a);
    row[9] = static_cast<float>(reward);  // every step, the terminating one included
    row[10] = (terminated || (truncation_as_terminal && truncated)) ? 1.0f : 0.0f;
    position[m] = (position[m] + 1) % capacity;
    size[m] = size[m] + 1 < capacity ? size[m] + 1 : capacity;

    episode_return[m] += static_cast<double>(static_cast<float>(reward));  // numpy adds the float32 reward
    const double decayed = epsilon[m] * eps_decay;
    epsilon[m] = decayed > eps_end ? decayed : eps_end;  // numpy's maximum(eps_end, decayed), no NaN here
  }
  return count;
}

}  // extern "C"
