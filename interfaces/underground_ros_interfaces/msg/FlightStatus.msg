# The state of the simulator's current or last flight (/task/status), and a finished flight's figures.

string IDLE = "idle"
string FLYING = "flying"
string SUCCEEDED = "succeeded"
string COLLIDED = "collided"
string TIMED_OUT = "timed_out"
string PREEMPTED = "preempted"
string CANCELED = "canceled"
string REJECTED = "rejected"

std_msgs/Header header        # stamp: sim time of the step it was published at; frame_id: map
string state                  # one of the constants above
string reason                 # why a goal was rejected ("" otherwise)
uint32 flight                 # flight number, from 1 (0 before the first flight)
bool has_goal                 # false before the first flight, and for a rejected goal
geometry_msgs/Point goal      # the flight's goal [m; map]
builtin_interfaces/Time goal_stamp  # header stamp of the goal message flown (rejected: of the goal refused)

# Figures of a finished flight (terminal states; zero or NaN while flying).
float64 duration_s            # sim time flown [s]
float64 t_done_s              # duration of a successful flight [s]; NaN otherwise
float64 mean_speed            # time average of |v| [m/s]
float64 path_length_m         # [m]
float64 mean_thrust_n         # mean rotor thrust k*u per rotor [N]
uint32 steps                  # commands applied
uint32 stale_steps            # realtime steps flown without the command stamped for them
uint32 failsafe_steps         # realtime steps flown by the failsafe hold
uint32 foreign_commands       # commands refused for lacking the run's token
float64 command_timeout_s     # realtime: the failsafe engages after this long without a command [s]
