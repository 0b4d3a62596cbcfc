"""Launch the virtual gyro (fusion_node) next to the IMU drivers of the array.

    ros2 launch virtual_gyro virtual_gyro.launch.py \
        calibration_file:=$HOME/array_cal.yaml \
        remappings:='/imu0/data:=/imu_front/imu/data_raw /imu1/data:=/imu_rear/imu/data_raw'

Launch arguments:
  params_file       the node's params YAML (default: the package's config/virtual_gyro.yaml)
  calibration_file  calibration YAML; overrides the params file's calibration_file when not empty
  namespace         namespace of the node (the fused output is <namespace>/virtual_gyro/imu)
  node_name         name of the node (default fusion_node)
  use_sim_time      true to follow /clock (e.g. `ros2 bag play --clock`)
  remappings        space-separated FROM:=TO topic remappings, e.g. from the calibration's input
                    topics to the drivers' topics in their own namespaces
  log_level         rclcpp/rclpy log level (default info)
"""

from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription


def _remap_rules(text: str) -> list[tuple[str, str]]:
    rules = []
    for item in text.replace(',', ' ').split():
        src, sep, dst = item.partition(':=')
        if not sep or not src or not dst:
            raise RuntimeError(f"remappings: expected FROM:=TO, got '{item}'")
        rules.append((src, dst))
    return rules


def _fusion_node(context, *args, **kwargs):
    def arg(name: str) -> str:
        return LaunchConfiguration(name).perform(context)

    overrides = {'use_sim_time': arg('use_sim_time').strip().lower() in ('true', '1', 'yes')}
    calibration = arg('calibration_file').strip()
    if calibration:
        overrides['calibration_file'] = calibration
    return [Node(
        package='virtual_gyro',
        executable='fusion_node',
        name=arg('node_name'),
        namespace=arg('namespace'),
        output='screen',
        emulate_tty=True,
        parameters=[arg('params_file'), overrides],
        remappings=_remap_rules(arg('remappings')),
        arguments=['--ros-args', '--log-level', arg('log_level')],
    )]


def generate_launch_description() -> LaunchDescription:
    default_params = PathJoinSubstitution([FindPackageShare('virtual_gyro'), 'config', 'virtual_gyro.yaml'])
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='params YAML of fusion_node'),
        DeclareLaunchArgument('calibration_file', default_value='',
                              description='calibration YAML (overrides the params file when set)'),
        DeclareLaunchArgument('namespace', default_value='', description='namespace of the node'),
        DeclareLaunchArgument('node_name', default_value='fusion_node', description='name of the node'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='follow /clock (ros2 bag play --clock)'),
        DeclareLaunchArgument('remappings', default_value='',
                              description="space-separated 'FROM:=TO' topic remappings"),
        DeclareLaunchArgument('log_level', default_value='info', description='log level'),
        OpaqueFunction(function=_fusion_node),
    ])
